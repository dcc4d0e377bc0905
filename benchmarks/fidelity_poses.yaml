# Issue 21 §3: fidelity_cpu.yaml (tiny, batch 8, N_g 4,096, 3 seeds, the same evaluation) on sim-longdress-poses,
# sim-longdress with 86 training frames instead of 52 (34 more random poses; the same 12 test frames). Same steps,
# so the same frame visits: if the hybrid's distance deficit on unseen poses comes from too few training poses, it
# shrinks here against fidelity_cpu's sim-longdress at 75 and 150 steps.
# Run: benchmarks/fidelity.py --config benchmarks/fidelity_poses.yaml --train-split
preset: tiny
train:
  epochs: 100000  # the curve's last step ends each run
  batch_size: 8
  device: cpu
  checkpoint_every: 0
  log_every: 5
  generated_points: 4096
  loss: {normal_start_epoch: 1}
  model: {flip: posed-x}
curve: [75, 150]  # fidelity_cpu.yaml evaluates the 52-frame runs at these steps too
convergence: {window: 0.25, tolerance: 0.02}
seeds: [0, 1, 2]
subjects:
  sim-longdress-poses: {}
variants:
  hybrid: {}
  deform-only: {deform_only: true}
eval:
  split: test
  frames: 4
  views: [front, back, left, right]
  pictures: 1
  gt_mesh: false
  protocols: [official]
