# Embedded demo subject: the anny body in a procedural longdress, exact ground truth, no licensed assets.
id: demo-longdress
description: "ankle-length flowing dress: very loose"
source: demo
body:
  model: anny
  phenotype: {gender: 1.0, age: 0.67, muscle: 0.5, weight: 0.5, height: 0.5, proportions: 0.5}
garment:
  type: longdress
frames:
  scan_points: 40000
  seed: 0
  sequences:
    - {name: rest, kind: rest, frames: 1, split: train}
    - {name: walk, kind: walk, frames: 36, split: train}
    - {name: random-a, kind: random, frames: 15, seed: 1, split: train}
    - {name: random-b, kind: random, frames: 12, seed: 2, split: test}
stages:
  render: {resolution: 1024}
  segment: {backend: auto}
  shards: {frames_per_shard: 32}
