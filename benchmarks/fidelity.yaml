# The fidelity experiment (benchmarks/fidelity.py): hybrid FreeCloth vs its deform-only ablation (the paper's Ours*),
# the same config and the same number of steps, 3 seeds each, on the demo subjects; sized for ~30 min on 2 cores.
#
# `train` holds model.train.config.TrainConfig overrides of the `tiny` preset (tiny widths),
# `subjects` per-subject overrides, `variants` each variant's overrides (the first is the baseline of the comparison),
# `steps` the training steps per run (the run stops there: a time box), `eval` model.eval.protocol.evaluate_run options
# (both protocols; `frames` the first N test frames). N_g follows the garment (generated_points: garment): 8 x 64 x 64 =
# 32,768 for the long dress, 8 x 32 x 64 = 16,384 for the skirt (REFERENCE §1); deform-only has no generator.
preset: tiny
train:
  epochs: 100
  batch_size: 2
  device: cpu
  checkpoint_every: 0
  log_every: 5
  generated_points: garment
  loss: {normal_start_epoch: 1}
  model: {flip: posed-x}  # the official flip (`ours` too); `tiny` alone keeps the older mirror-swap
steps: 120
seeds: [0, 1, 2]
subjects:
  demo-longdress: {}
  demo-skirt: {}
variants:
  hybrid: {}
  deform-only: {deform_only: true}
eval:
  split: test
  frames: 4
  views: [front, back, left, right]
  pictures: 1
  gt_mesh: false
