# fidelity_cpu.yaml's hybrid with as many generated points as the deform-only model has body points in the loose
# region (11,565 on sim-longdress's cut map; N_g 12,288, the next multiple of the generator's grid), so both variants
# output 40,898 points after the protocol's FPS (with N_g 4,096 the hybrid outputs only 33,429): the same outputs on
# both sides. Run: benchmarks/fidelity.py --config benchmarks/fidelity_cpu_equal.yaml (compare with fidelity_cpu's
# deform-only at the same steps).
preset: tiny
train:
  epochs: 100000  # the curve's last step ends each run
  batch_size: 8
  device: cpu
  checkpoint_every: 0
  log_every: 5
  generated_points: 12288
  loss: {normal_start_epoch: 1}
  model: {flip: posed-x}
curve: [75, 150]
convergence: {window: 0.25, tolerance: 0.02}
seeds: [0, 1, 2]
subjects:
  sim-longdress: {}
variants:
  hybrid-ng12288: {}
eval:
  split: test
  frames: 4
  views: [front, back, left, right]
  pictures: 1
  gt_mesh: false
  protocols: [official]
