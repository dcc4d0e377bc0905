# fidelity_cpu.yaml's hybrid with as many generated points as the deform-only model has body points in the loose
# region, so both variants output the same number of points after the protocol's FPS: the same outputs on both
# sides. N_g is the next multiple of the generator's grid (8 primitives x 64 columns) above the subject's loose-region
# body points: sim-longdress 11,565 -> 12,288 (with 4,096 the hybrid outputs 33,429 points against 40,898),
# sim-skirt 6,936 -> 7,168 (with 4,096: 38,058 against 40,898). Run: benchmarks/fidelity.py --config
# benchmarks/fidelity_cpu_equal.yaml (compare with fidelity_cpu's deform-only at the same steps).
preset: tiny
train:
  epochs: 100000  # the curve's last step ends each run
  batch_size: 8
  device: cpu
  checkpoint_every: 0
  log_every: 5
  generated_points: 12288  # sim-longdress's; each subject below sets its own
  loss: {normal_start_epoch: 1}
  model: {flip: posed-x}
curve: [75, 150]
convergence: {window: 0.25, tolerance: 0.02}
seeds: [0, 1, 2]
subjects:
  sim-longdress: {generated_points: 12288}
  sim-skirt: {generated_points: 7168}
variants:
  hybrid-equal: {}
eval:
  split: test
  frames: 4
  views: [front, back, left, right]
  pictures: 1
  gt_mesh: false
  protocols: [official]
