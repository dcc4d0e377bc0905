# The fidelity experiment scaled to fit one sitting on a 2-core CPU (benchmarks/fidelity.py --config
# benchmarks/fidelity_cpu.yaml): fidelity.yaml with the hybrid generating N_g = 4,096 points instead of the paper's
# 32,768 for the long dress (one training step at 32,768 costs about 4x; the paper's own N_g ablation reports that
# 4,096 lowers CD and raises FID). Everything else — tiny widths, batch 8, the data, the curve, the seeds, the
# evaluation — is the same for both variants. The full-size experiment is fidelity.yaml. With 4,096 generated points the
# hybrid outputs 33,429 points against deform-only's 40,898: fidelity_cpu_equal.yaml runs it with equal outputs.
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
curve: [30, 75, 150, 225, 300]  # 30 and 75: the frame visits of the earlier 120- and 300-step runs at batch 2
convergence: {window: 0.25, tolerance: 0.02}
seeds: [0, 1, 2]
subjects:  # in the issue's order; sim-longdress is the paper's case
  sim-longdress: {}
  sim-skirt: {}
  demo-longdress: {}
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
