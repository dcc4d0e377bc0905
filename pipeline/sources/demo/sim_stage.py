"""The frames of simulated garments: drape once, simulate every pose sequence in order (one sequence per worker:
warp's CPU kernels use one thread), check every kept frame's quality, then scan the frames in parallel. The frames
stage (``pipeline.stages.frames``) calls `simulated_frames` with plain arguments: this module knows no stage.

Each sequence starts from the same draped state at the rest pose, so sequences are independent (each has its own
blend / warm-up before its first kept frame) and run in parallel; inside a sequence frames are simulated in order.
A finished sequence is checkpointed under ``<cache>/sim-checkpoints/<key>/`` (atomic npz): a run killed mid-way
resumes from the finished sequences and, the simulation being deterministic, writes the same artifact; the
checkpoints are removed once the artifact is complete.
"""

from __future__ import annotations

import hashlib
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io import canonical_json, load_npz, save_npz
from pipeline.sources.demo.cloth_checks import check_quality, cloth_quality, mesh_edges
from pipeline.sources.demo.simulate import (
    ClothRest,
    ClothSim,
    cloth_rest,
    configure_warp_cache,
    drape,
    run_drive,
    sequence_drive,
)

SIM_VERSION = "1"  # enters the checkpoint key: bump when the simulation's results change
_W: dict[str, Any] = {}


def _init(state: dict[str, Any]) -> None:
    _W.clear()
    _W.update(state)
    configure_warp_cache(state["cache_root"])


def _pose_fn(model: Any) -> Any:
    def fn(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r = model.pose(np.asarray(pose, np.float32))
        return np.asarray(r.vertices, np.float32), np.asarray(r.transforms, np.float32)

    return fn


def _sequence_job(i: int) -> dict[str, Any]:
    """Simulate sequence i of _W['sequences'] from the draped state -> {positions (K, Vc, 3), cpu_s, drive_frames,
    steps}; reuses / writes its checkpoint."""
    ck: Path = _W["checkpoints"] / f"seq{i:03d}.npz"
    if ck.is_file():
        z = load_npz(ck)
        return {
            "positions": z["positions"],
            "cpu_s": float(z["cpu_s"][0]),
            "drive_frames": int(z["drive_frames"][0]),
            "steps": int(z["steps"][0]),
            "resumed": True,
        }
    kind, kept_poses = _W["sequences"][i]
    model, rest, spec = _W["model"], _W["rest"], _W["garment"]
    t0 = time.process_time()
    sim = ClothSim(rest, _W["rest_body"], _W["body"]["faces"], spec.sim)
    sim.set_state(*_W["draped"])
    drive = sequence_drive(kind, kept_poses, _W["rest_pose"], spec.sim)
    pos = run_drive(sim, drive, _pose_fn(model))
    cpu = time.process_time() - t0
    out = {"positions": pos, "cpu_s": cpu, "drive_frames": len(drive.poses), "steps": sim.steps}
    save_npz(
        ck,
        positions=pos,
        cpu_s=np.array([cpu]),
        drive_frames=np.array([len(drive.poses)]),
        steps=np.array([sim.steps]),
    )
    return {**out, "resumed": False}


def _scan_job(job: tuple[int, np.ndarray, int, np.ndarray]) -> tuple[int, dict[str, np.ndarray]]:
    from pipeline.sources.demo.sim_frames import build_sim_frame

    fid, pose, seed, garment_vertices = job
    rest: ClothRest = _W["rest"]
    arrays = build_sim_frame(
        _W["model"],
        _W["body"],
        pose,
        garment_vertices,
        rest.faces,
        rest.rows,
        rest.cols,
        _W["garment"],
        _W["n_scan"],
        seed,
        _W["scan"],
    )
    return fid, arrays


def checkpoint_dir(cache_root: Path, params: Any, stage_version: str, body_key: str) -> Path:
    """``<cache_root>/sim-checkpoints/<key>``: the key covers what the simulation depends on (`params`: the frames
    stage's garment and pose sequences; its version; the body artifact's key), not the quality bounds, so a run that
    failed its checks resumes after the bounds are changed."""
    garment = params.garment.model_dump(mode="json")  # the dump the key was made of when this field was a dict
    if "sim" in garment:
        garment["sim"] = {k: v for k, v in garment["sim"].items() if k != "checks"}
    key = hashlib.sha256(
        canonical_json(
            {
                "sim": SIM_VERSION,
                "stage": stage_version,
                "body": body_key,
                "garment": garment,
                "sequences": [s.model_dump(mode="json") for s in params.frames.sequences],
            }
        ).encode()
    ).hexdigest()
    return Path(cache_root) / "sim-checkpoints" / key[:32]


def _drape_state(model: Any, body: Mapping[str, np.ndarray], garment: Any, ck: Path) -> dict[str, Any]:
    """The rest shape, the rest-pose body and the draped cloth state (checkpointed like the sequences)."""
    from pipeline.sources.demo.rig import garment_rig

    rest_pose = np.asarray(model.rest_pose(), dtype=np.float32)
    posed = model.pose(rest_pose)
    rest_body = np.asarray(posed.vertices, np.float32)
    rest = cloth_rest(garment_rig(dict(body)), rest_body, np.asarray(posed.transforms, np.float32), garment)
    f = ck / "drape.npz"
    t0 = time.process_time()
    if f.is_file():
        z = load_npz(f)
        draped = (z["positions"], z["velocities"])
    else:
        sim = ClothSim(rest, rest_body, body["faces"], garment.sim)
        drape(sim, rest_body, rest.pins(posed.transforms), garment.sim.drape_s)
        draped = (sim.positions, sim.velocities)
        save_npz(f, positions=draped[0], velocities=draped[1])
    return {
        "rest": rest,
        "rest_body": rest_body,
        "rest_pose": rest_pose,
        "draped": draped,
        "drape_cpu_s": time.process_time() - t0,
    }


# An ordered parallel map with progress, `StageContext.map`'s signature: (fn, items, initializer, initargs, labels=)
ParallelMap = Callable[..., list[Any]]


def simulated_frames(
    params: Any,
    cache_root: Path,
    checkpoints: Path,
    state: dict[str, Any],
    jobs: Sequence[tuple[int, np.ndarray, int]],
    records: Sequence[dict[str, Any]],
    parallel_map: ParallelMap,
) -> tuple[list[tuple[int, dict[str, np.ndarray]]], dict[str, Any]]:
    """The frames of a simulated-garment subject. params: the frames stage's params (garment, frames.sequences);
    cache_root: warp's kernel cache lives under it; checkpoints: the folder of the finished sequences
    (`checkpoint_dir`), removed at the end; state: the procedural path's worker state (model, body, garment, n_scan,
    scan); jobs: (frame id, pose, seed) in frame order; records: the index records (sequence, index); parallel_map:
    runs the sequences and then the scans over the workers, reporting progress (the frames stage passes its own).

    Returns ([(frame id, arrays)], {"records": {frame id: {quality...}}, "stats": {...}}) and raises FreeclothError
    naming the first frame whose quality is out of bounds.
    """
    p = params
    configure_warp_cache(cache_root)
    garment = state["garment"]
    ck = checkpoints
    ck.mkdir(parents=True, exist_ok=True)
    t_wall = time.perf_counter()
    base = _drape_state(state["model"], state["body"], garment, ck)
    by_seq: dict[str, list[int]] = {}
    for r in records:
        by_seq.setdefault(r["sequence"], []).append(r["id"])
    poses = {fid: pose for fid, pose, _ in jobs}
    sequences = [(s.kind, np.stack([poses[f] for f in by_seq[s.name]])) for s in p.frames.sequences]
    sim_state = {**state, **base, "sequences": sequences, "checkpoints": ck, "cache_root": str(cache_root)}
    labels = [f"sequence {s.name}" for s in p.frames.sequences]
    results = parallel_map(_sequence_job, list(range(len(sequences))), _init, (sim_state,), labels=labels)
    t_sim = time.perf_counter() - t_wall

    rest: ClothRest = base["rest"]
    edges = mesh_edges(rest.faces)
    rest_len = np.linalg.norm(rest.vertices[edges[:, 0]] - rest.vertices[edges[:, 1]], axis=1)
    model, body = state["model"], state["body"]
    garment_at: dict[int, np.ndarray] = {}
    quality: dict[int, dict[str, Any]] = {}
    for s, res in zip(p.frames.sequences, results, strict=True):
        for k, fid in enumerate(by_seq[s.name]):
            garment_at[fid] = res["positions"][k]
            body_v = np.asarray(model.pose(poses[fid]).vertices, np.float32)
            q = cloth_quality(
                garment_at[fid],
                rest.faces,
                rest_len,
                edges,
                body_v,
                body["faces"],
                garment.sim.checks.penetration_depth,
            )
            check_quality(q, garment.sim.checks, f"frames: frame {fid} (sequence {s.name}, #{k})")
            quality[fid] = q
    scan_jobs = [(fid, pose, seed, garment_at[fid]) for fid, pose, seed in jobs]
    frames = parallel_map(_scan_job, scan_jobs, _init, (sim_state,), labels=[f"frame {j[0]}" for j in jobs])
    cpu = sum(r["cpu_s"] for r in results)
    drive_frames = sum(r["drive_frames"] for r in results)
    stats = _stats(quality, results, base, rest, garment, cpu, drive_frames, t_sim)
    shutil.rmtree(ck, ignore_errors=True)  # the artifact holds everything from here on
    return frames, {"records": quality, "stats": stats}


def _stats(
    quality: Mapping[int, Mapping[str, Any]],
    results: Sequence[Mapping[str, Any]],
    base: Mapping[str, Any],
    rest: ClothRest,
    garment: Any,
    cpu: float,
    drive_frames: int,
    wall: float,
) -> dict[str, Any]:
    """The manifest's simulation summary: sizes, times, bounds and the worst value of every quality figure."""
    q = list(quality.values())
    steps = int(sum(r["steps"] for r in results))
    worst = {
        k: (max if k != "min_sdf" else min)(float(x[k]) for x in q)
        for k in ("penetrating", "min_sdf", "body_crossings", "self_crossings", "stretch_p99", "stretch_max")
    }
    return {
        "sim": {
            "cloth_vertices": len(rest.vertices),
            "cloth_faces": len(rest.faces),
            "drive_frames": drive_frames,
            "solver_steps": steps,
            "cpu_s": round(cpu, 2),
            # CPU seconds per simulated 1/fps (`substeps` solver steps), one process: warp's CPU kernels use 1 thread
            "s_per_frame_per_core": round(cpu / max(steps, 1) * garment.sim.substeps, 4),
            "drape_cpu_s": round(float(base["drape_cpu_s"]), 2),
            "simulate_wall_s": round(wall, 2),
            "resumed_sequences": int(sum(bool(r["resumed"]) for r in results)),
            "bounds": garment.sim.checks.model_dump(mode="json"),
            "worst": worst,
        },
        "quality": {str(fid): dict(v) for fid, v in sorted(quality.items())},
    }
