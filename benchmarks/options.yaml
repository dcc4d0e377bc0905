# The named options of the `ours` preset against the official choices and the legacy condition points
# (benchmarks/fidelity.py --config benchmarks/options.yaml): demo-skirt, tiny widths, batch 8 (the batch the
# generator's BatchNorm needs; the table was first measured at batch 2), 40 steps, 3 seeds.
#   ours        the tiny preset as is (the pre-issue-11 options: mirror-swap flip, vertex / artifact normals,
#               replicated unclothed normals; the pool of area-uniform condition sets)
#   posed-x     the official flip (negate x of the posed condition only, no left/right swap)
#   fixed-set   one area-uniform condition set for every item (no per-item variation)
#   legacy-uv   the pre-issue-11 condition: one index set drawn from the UV body points with replacement
#   official-options  all four official model options (posed-x flip, face normals, predicted unclothed normals)
preset: tiny
train:
  epochs: 100000  # `steps` ends each run
  batch_size: 8
  device: cpu
  checkpoint_every: 0
  log_every: 5
  generated_points: garment
  loss: {normal_start_epoch: 1}
steps: 40
seeds: [0, 1, 2]
subjects:
  demo-skirt: {}
variants:
  ours: {}
  posed-x: {model: {flip: posed-x}}
  fixed-set: {model: {condition_sampling: first}}
  legacy-uv: {model: {condition_sampling: uv}}
  official-options: {model: {flip: posed-x, condition_normals: face, body_normals: face, unclothed_normals: predicted}}
eval:
  split: test
  frames: 4
  views: [front, back]
  pictures: 1
  gt_mesh: false
