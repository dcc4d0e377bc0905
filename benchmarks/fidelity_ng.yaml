# The paper's N_g ablation on the hybrid (benchmarks/fidelity.py --config benchmarks/fidelity_ng.yaml): the same
# config as fidelity.yaml, the generator making 4,096 / 16,384 / 32,768 points. The paper (supp.): CD falls from 14.06
# to 6.57 when N_g goes from 32,768 to 4,096 while FID rises — Chamfer penalises dense generation.
preset: tiny
train:
  epochs: 100000
  batch_size: 8
  device: cpu
  checkpoint_every: 0
  log_every: 5
  loss: {normal_start_epoch: 1}
  model: {flip: posed-x}
curve: [75, 150]
convergence: {window: 0.25, tolerance: 0.02}
seeds: [0, 1, 2]
subjects:
  sim-longdress: {}
variants:
  ng-16384: {generated_points: 16384}
  ng-32768: {generated_points: 32768}
  # the same run config as fidelity_cpu.yaml's hybrid (whose 150-step evaluation is the 4,096 row of the README's
  # table): `--variants ng-16384 ng-32768` skips retraining it
  ng-4096: {generated_points: 4096}
eval:
  split: test
  frames: 4
  views: [front, back, left, right]
  pictures: 1
  gt_mesh: false
  protocols: [official]
