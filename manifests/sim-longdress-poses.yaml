# sim-longdress with 34 more random training poses (issue 21 §3: does the hybrid's generalisation gap shrink with
# more training poses?). The first four sequences are sim-longdress's, in the same order, so the 12 test frames are
# the same poses simulated from the same history; the extra poses come after them. 86 training frames, 12 test.
# (48 extra poses failed the explosion check at the 35th: cloth 0.635 m from the body > 0.6; each random frame has
# its own seeded stream, so the first 34 are the same poses and passed.)
id: sim-longdress-poses
description: "sim-longdress with 86 training frames (34 more random poses)"
source: demo
body:
  model: anny
  phenotype: {gender: 1.0, age: 0.67, muscle: 0.5, weight: 0.5, height: 0.5, proportions: 0.5}
garment:
  type: longdress
  mode: simulated
  sim: {columns: 80, row_spacing: 0.025}
frames:
  scan_points: 40000
  seed: 0
  scan: {mode: fused}
  sequences:
    - {name: rest, kind: rest, frames: 1, split: train}
    - {name: walk, kind: walk, frames: 36, split: train}
    - {name: random-a, kind: random, frames: 15, seed: 1, split: train}
    - {name: random-b, kind: random, frames: 12, seed: 2, split: test}
    - {name: random-c, kind: random, frames: 34, seed: 3, split: train}
stages:
  render: {resolution: 1024}
  segment: {backend: auto}
  shards: {frames_per_shard: 32}
