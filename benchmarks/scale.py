"""Scale-out figures (issue 14), printed in one run.

1. Preprocessing: the same K small subjects built from a cold cache to the shards (the whole DAG) by the local
   executor (1 and 2 workers: with several subjects, one forked process per subject, up to the worker count, each
   running its DAG serially) and by Ray (a local Ray of 1 and 2 CPUs; every stage and frame a task, subjects side by
   side). Every configuration does the same work and writes hash-identical artifacts (checked and printed). A
   warm-up subject first compiles warp's kernels into a kernel cache every configuration shares (the one-time cost
   of a machine's first run), so the first configuration timed does not pay for the others. Figures: frames/s and
   subjects/min of the whole DAG (every stage, cold start of the pool / workers included; Ray's own start-up
   printed apart).
2. Ray's overhead: start-up, and per task on warm workers (a bare no-op task, and a no-op item through
   `RayExecutor.map`, which adds the initializer hand-off and the failure bookkeeping).
3. Training, tiny preset on one subject's shards, the same global batch (2 frames): 1 process (1 torch thread),
   1 process (2 threads) and 2 gloo processes under torchrun (1 thread each); samples/s over the steps after the
   first (the per-step seconds rank 0 logs), and each step's loss, so the 2-process drift can be set against the
   1-process drift from the thread count alone.

The machine's load average is printed before and after: on a shared machine the scaling figures are not fair.
The subjects use the demo source (procedural garments) unless --sim (cloth-simulated garments, much slower).

Run: .venv/bin/python benchmarks/scale.py [--subjects 2] [--frames 6] [--epochs 2] [--sim] [--garments skirt,dress]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MANIFEST = """
id: {id}
source: demo
body:
  phenotype: {{gender: {gender}, age: 0.67}}
garment:
  type: {garment}
{mode}
frames:
  scan_points: 8000
  seed: {seed}
  sequences:
    - {{name: rest, kind: rest, frames: 1, split: train}}
    - {{name: walk, kind: walk, frames: {walk}, split: train}}
    - {{name: random-t, kind: random, frames: 1, seed: 5, split: test}}
stages:
  render: {{resolution: 512}}
  shards: {{frames_per_shard: 4, leg_samples: 256}}
"""
GARMENTS = ("skirt", "dress", "longdress")


def load() -> str:
    return "load average " + ", ".join(f"{x:.2f}" for x in os.getloadavg()) + f" on {os.cpu_count()} cores"


def make_subjects(folder: Path, k: int, frames: int, sim: bool, garments: tuple[str, ...]) -> list[Path]:
    out = []
    for i in range(k):
        text = MANIFEST.format(
            id=f"scale-{i}",
            gender=1.0 - 0.25 * i,
            garment=garments[i % len(garments)],
            mode="  mode: simulated\n" if sim else "",
            seed=i,
            walk=max(1, frames - 2),
        )
        if sim:
            text = text.replace("  seed: ", "  scan: {mode: fused}\n  seed: ")
        p = folder / f"scale-{i}.yaml"
        p.write_text(text)
        out.append(p)
    return out


def fresh_cache(root: Path, warp: Path):
    """An empty cache sharing the body-model data and warp's kernel cache (`warp`): every configuration builds
    every artifact, none compiles kernels (the warm-up did, as the first run on a machine does once)."""
    from pipeline.body.anny import default_cache_dir
    from pipeline.engine.cache import Cache

    models = default_cache_dir() / "models"
    models.mkdir(parents=True, exist_ok=True)
    root.mkdir(parents=True)
    (root / "models").symlink_to(models, target_is_directory=True)
    warp.mkdir(parents=True, exist_ok=True)
    (root / "warp").symlink_to(warp, target_is_directory=True)
    return Cache(root)


def warm_up(subject, work: Path) -> float:
    """One small subject through the whole DAG on a throwaway cache, in this process: warp compiles its kernels into
    the shared kernel cache, and this process has the libraries imported, before any configuration is timed (the
    serial configuration runs here, the pool's children are forked from here: without it the first configuration
    timed would pay for both). Returns its seconds."""
    from pipeline.engine.executors import LocalExecutor

    t0 = time.perf_counter()
    preprocess([subject], fresh_cache(work / "cache-warm-up", work / "warp"), LocalExecutor(1))
    return time.perf_counter() - t0


def preprocess(subjects, cache, executor) -> tuple[float, list]:
    from pipeline.dag import PIPELINE
    from pipeline.engine.batch import run_subjects
    from pipeline.engine.cache import NullReporter

    t0 = time.perf_counter()
    outcomes = run_subjects(PIPELINE, subjects, cache, ["shards"], executor, NullReporter())
    wall = time.perf_counter() - t0
    bad = [o.error for o in outcomes if o.error]
    if bad:
        raise SystemExit("preprocessing failed: " + "; ".join(bad))
    return wall, outcomes


def hashes(outcomes) -> dict:
    return {
        (o.subject, st): {k: v["sha256"] for k, v in r.artifact.manifest["files"].items()}
        for o in outcomes
        for st, r in o.results.items()
    }


def bench_preprocess(subjects, work: Path) -> tuple[list[tuple[str, float, float]], bool]:
    from pipeline.engine.executors import LocalExecutor, RayExecutor

    n_frames = sum(sum(q.frames for q in s.frames.sequences) for s in subjects)
    rows, ref, same = [], None, True
    configs = [("process pool, 1 worker", 1, "local"), ("process pool, 2 workers", 2, "local")]
    configs += [("Ray, 1 CPU", 1, "ray"), ("Ray, 2 CPUs", 2, "ray")]
    for name, w, kind in configs:
        cache = fresh_cache(work / f"cache-{kind}-{w}", work / "warp")
        if kind == "local":
            wall, out = preprocess(subjects, cache, LocalExecutor(w))
        else:
            t0 = time.perf_counter()
            ex = RayExecutor(num_cpus=w, object_store_mb=512).start()
            print(f"  Ray start-up ({w} CPU): {time.perf_counter() - t0:.1f} s (not in the figures below)")
            try:
                wall, out = preprocess(subjects, cache, ex)
            finally:
                ex.close()
        h = hashes(out)
        ref = ref or h
        same = same and h == ref
        rows.append((name, n_frames / wall, 60 * len(subjects) / wall))
        per = ", ".join(f"{o.subject} {o.seconds:.0f} s" for o in out)
        print(f"  {name:<24} {wall:7.1f} s   (per subject: {per}; {load()})", flush=True)
    return rows, same


def bench_ray_overhead(n: int = 400) -> dict[str, float]:
    import ray

    from pipeline.engine.executors import RayExecutor

    t0 = time.perf_counter()
    ex = RayExecutor(num_cpus=2, object_store_mb=256).start()
    startup = time.perf_counter() - t0
    try:

        @ray.remote(num_cpus=1)
        def noop(x: int) -> int:
            return x

        ray.get([noop.remote(i) for i in range(8)])  # start the workers
        t0 = time.perf_counter()
        ray.get([noop.remote(i) for i in range(n)])
        bare = (time.perf_counter() - t0) / n
        t0 = time.perf_counter()
        ray.get(noop.remote(0))
        latency = time.perf_counter() - t0
        ex.map(abs, list(range(8)))  # warm: the workers import the executor module
        t0 = time.perf_counter()
        ex.map(abs, list(range(n)))
        mapped = (time.perf_counter() - t0) / n
    finally:
        ex.close()
    return {"startup": startup, "bare": bare, "latency": latency, "mapped": mapped}


def train_run(subject: str, cache: Path, manifests: Path, run: Path, epochs: int, procs: int, threads: int) -> dict:
    env = dict(os.environ, FREECLOTH_CACHE=str(cache), FREECLOTH_MANIFESTS=str(manifests))
    env.update(OMP_NUM_THREADS=str(threads), PYTHONWARNINGS="ignore")
    args = ["-q", "train", subject, "--preset", "tiny", "--device", "cpu", "--epochs", str(epochs)]
    args += ["--run-dir", str(run)]
    if procs == 1:
        cmd = [sys.executable, str(ROOT / "cli.py"), *args]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(procs)]
        cmd += ["-m", "cli", *args]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    if r.returncode:
        raise SystemExit(f"training failed ({procs} processes): {r.stderr[-2000:]}")
    steps = [x for x in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if x["kind"] == "step"]
    timed = steps[1:]  # the first step builds the body SDF and warms caches
    samples = sum(len(s["frames"]) for s in timed)
    return {"wall": wall, "samples_s": samples / sum(s["seconds"] for s in timed), "losses": [s["loss"] for s in steps]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=2)
    ap.add_argument("--frames", type=int, default=6, help="frames per subject")
    ap.add_argument("--epochs", type=int, default=2, help="training epochs (2 steps each on the small subjects)")
    ap.add_argument("--sim", action="store_true", help="cloth-simulated garments (issue 12's source)")
    ap.add_argument("--garments", default=",".join(GARMENTS),
                    help="garment types the subjects cycle through (one type: subjects of equal cost)")  # fmt: skip
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from pipeline.subject import load_subject

    garments = tuple(args.garments.split(","))
    print(f"scale benchmark: {args.subjects} subjects x {args.frames} frames ({', '.join(garments)}), "
          f"{'simulated' if args.sim else 'demo'} source; before: {load()}", flush=True)  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="freecloth-scale-") as tmp:
        work = Path(tmp)
        (work / "m").mkdir()
        subjects = [load_subject(p) for p in make_subjects(work / "m", args.subjects, args.frames, args.sim, garments)]
        (work / "w").mkdir()
        warm = load_subject(make_subjects(work / "w", 1, 3, args.sim, garments)[0])
        print(f"\nwarm-up (not in the figures): {warm_up(warm, work):.1f} s, one 3-frame subject in this process")
        print("\n1. preprocessing, whole DAG from a cold cache (shared: body-model data, warp kernels):")
        rows, same = bench_preprocess(subjects, work)
        print(f"  {'':<24} {'frames/s':>9} {'subjects/min':>13}  vs 1 worker")
        for name, fps, spm in rows:
            ref = rows[0] if name.startswith("process") else rows[2]
            print(f"  {name:<24} {fps:9.3f} {spm:13.2f}  {fps / ref[1]:5.2f}x")
        print(f"  artifacts of all 4 configurations hash-identical: {'yes' if same else 'NO'}")
        print("  (process pool: one forked process per subject, up to the worker count, its DAG serial inside; Ray:")
        print("   every stage and frame a task, subjects side by side; goal >= 1.8x from 1 to 2 workers)")

        print("\n2. Ray overhead (local Ray, 2 CPUs):", flush=True)
        o = bench_ray_overhead()
        print(f"  start-up {o['startup']:.1f} s; one task round trip {o['latency'] * 1e3:.1f} ms")
        print(f"  per task, 400 in flight: bare no-op {o['bare'] * 1e3:.2f} ms, no-op item via RayExecutor.map "
              f"{o['mapped'] * 1e3:.2f} ms")  # fmt: skip

        print("\n3. training, tiny preset, global batch 2, on the first subject's shards:", flush=True)
        cache = work / "cache-local-1"
        epochs = args.epochs
        res = {}
        for name, procs, threads in (("1 process, 1 thread", 1, 1), ("1 process, 2 threads", 1, 2),
                                     ("2 processes (gloo)", 2, 1)):  # fmt: skip
            res[name] = train_run(subjects[0].id, cache, work / "m", work / f"run-{procs}-{threads}", epochs, procs,
                                  threads)  # fmt: skip
            print(f"  {name:<22} {res[name]['samples_s']:7.2f} samples/s  (command {res[name]['wall']:.1f} s)")
        one, two = res["1 process, 1 thread"], res["2 processes (gloo)"]
        print(f"  2 processes vs 1 process (1 thread): {two['samples_s'] / one['samples_s']:.2f}x")
        print("  loss per step (relative difference to 1 process, 1 thread):")
        for i, loss in enumerate(one["losses"]):
            d2 = abs(res["2 processes (gloo)"]["losses"][i] / loss - 1)
            dt = abs(res["1 process, 2 threads"]["losses"][i] / loss - 1)
            print(f"    step {i + 1}: {loss:9.4f}   2 processes {d2:8.1e}   1 process, 2 threads {dt:8.1e}")
    print(f"\nafter: {load()}")


if __name__ == "__main__":
    main()
