# The fidelity experiment (benchmarks/fidelity.py): hybrid FreeCloth vs its deform-only ablation (the paper's Ours*),
# trained with the same budget on the demo subjects, on CPU in a few minutes per run.
#
# `train` holds model.train.TrainConfig overrides of the `tiny` preset, applied to both variants (deform_only is set by
# the script). `subjects` adds per-subject overrides: the paper's generated-point counts, N_g = 8 primitives x 32 x 64 =
# 16,384 for skirts and 8 x 64 x 64 = 32,768 for long dresses (REFERENCE §1); the deform-only variant has no generator,
# so these only size the hybrid one. `eval` holds model.evaluate.evaluate_run options.
preset: tiny
train:
  epochs: 5
  batch_size: 2
  device: cpu
  seed: 0
  checkpoint_every: 0
  log_every: 5
  loss: {normal_start_epoch: 2}
subjects:
  demo-skirt: {model: {generator: {grid: [32, 64]}}}
  demo-longdress: {model: {generator: {grid: [64, 64]}}}
eval:
  split: test
  views: [front, back, left, right]
  resolution: 512
  pictures: 2
