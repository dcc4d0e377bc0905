# Issue 21 §3: why the hybrid loses the distances on sim-longdress. fidelity_cpu.yaml's hybrid (tiny, batch 8,
# N_g 4,096, 3 seeds) against two suspects, each a named option the official code does not have:
#   hybrid            the baseline, retrained (its numbers must equal fidelity_cpu.yaml's hybrid at the same steps)
#   anchored          model.generator.anchor "body": the generator's points start on the loose-region body points
#                     (offsets from fixed canonical anchors, zero-initialised output) instead of a blob at the origin
#   gen-lr-official   the generator's and codes' learning rates of the released code (5e-4) instead of the tiny
#                     preset's 3e-3, deformer unchanged
# Run: benchmarks/fidelity.py --config benchmarks/fidelity_suspects.yaml (deform-only at the same steps: fidelity_cpu).
preset: tiny
train:
  epochs: 100000
  batch_size: 8
  device: cpu
  checkpoint_every: 0
  log_every: 5
  generated_points: 4096
  loss: {normal_start_epoch: 1}
  model: {flip: posed-x}
curve: [75, 150]
convergence: {window: 0.25, tolerance: 0.02}
seeds: [0, 1, 2]
subjects:
  sim-longdress: {}
variants:
  hybrid: {}
  anchored: {model: {generator: {anchor: body}}}
  gen-lr-official: {lr_generator: 0.0005, lr_codes: 0.0005}
eval:
  split: test
  frames: 4
  views: [front, back, left, right]
  pictures: 1
  gt_mesh: false
  protocols: [official]
