# The fidelity experiment (benchmarks/fidelity.py): hybrid FreeCloth vs its deform-only ablation (the paper's Ours*),
# the same config and the same curve of training steps, 3 seeds each, as learning curves.
#
# `train` holds model.train.config.TrainConfig overrides of the `tiny` preset (tiny widths), `subjects` per-subject
# overrides, `variants` each variant's overrides (the first is the baseline of the comparison), `curve` the training
# steps at which every run is evaluated (the last ends the run), `convergence` the rule the script checks, `eval`
# model.eval.protocol.evaluate_run options (`frames`: the first N test frames).
#
# batch_size 8: the official and the paper's batch (the generator's part encoder batch-normalises its pooled global
# code over the items of a batch: at batch 2 that code is binary in training, continuous in evaluation; the earlier
# runs of this benchmark trained at 2). 52 training frames: 7 steps an epoch. Curve steps 30 and 75 are the frame visits
# of the earlier 120- and 300-step runs at batch 2. N_g follows the garment (generated_points: garment): 32,768 for
# the long dress, 16,384 for the skirt (the paper's); deform-only has no generator.
preset: tiny
train:
  epochs: 100000  # the curve's last step ends each run
  batch_size: 8
  device: cpu
  checkpoint_every: 0
  log_every: 5
  generated_points: garment
  loss: {normal_start_epoch: 1}
  model: {flip: posed-x}  # the official flip (`ours` too); `tiny` alone keeps the older mirror-swap
curve: [30, 75, 150, 225, 300]
convergence: {window: 0.25, tolerance: 0.02}
seeds: [0, 1, 2]
subjects:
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
