# Simulated subject: the anny body walking and posing in a cloth-simulated skirt (newton VBD on the CPU, draped at
# the rest pose, then simulated through the sequences in order), scanned capture-like: one welded surface with noise
# and scanner holes. Ground truth comes from the simulation; the segmenter sees only the welded scan.
id: sim-skirt
description: "short A-line skirt, cloth-simulated, capture-like fused scans"
source: demo
body:
  model: anny
  phenotype: {gender: 1.0, age: 0.67, muscle: 0.5, weight: 0.5, height: 0.5, proportions: 0.5}
garment:
  type: skirt
  mode: simulated
frames:
  scan_points: 40000
  seed: 0
  scan: {mode: fused}
  sequences:
    - {name: rest, kind: rest, frames: 1, split: train}
    - {name: walk, kind: walk, frames: 36, split: train}
    - {name: random-a, kind: random, frames: 15, seed: 1, split: train}
    - {name: random-b, kind: random, frames: 12, seed: 2, split: test}
stages:
  render: {resolution: 1024}
  segment: {backend: auto}
  shards: {frames_per_shard: 32}
