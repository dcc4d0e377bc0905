# Simulated subject: the anny body walking and posing in a cloth-simulated long dress (newton VBD on the CPU,
# draped at the rest pose, then simulated through the sequences in order), scanned capture-like: one welded surface
# with noise and scanner holes. Ground truth comes from the simulation; the segmenter sees only the welded scan.
id: sim-longdress
description: "ankle-length flowing dress, cloth-simulated, capture-like fused scans"
source: demo
body:
  model: anny
  phenotype: {gender: 1.0, age: 0.67, muscle: 0.5, weight: 0.5, height: 0.5, proportions: 0.5}
garment:
  type: longdress
  mode: simulated
  sim: {columns: 80, row_spacing: 0.025}  # ~3k cloth vertices: the CPU budget of 64 frames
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
