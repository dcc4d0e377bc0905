"""Simulated loose garments: newton's VBD cloth solver on warp's CPU device, the posed body as a moving collider.

The rest shape is the procedural loose garment of the spec built on the rest-pose body at the simulation's
resolution (`SimSpec.columns`, `row_spacing`; its waistband is left out). Its waist row is attached: those particles
are kinematic and follow the linear-blend skinning of their nearest body vertex. The cloth is draped under gravity at
the rest pose for `drape_s`, then each pose sequence is simulated in order from that draped state
(`sequence_drive`: a blend from the rest pose, warm-up gait cycles, moves between random poses with a hold), so the
garment's shape depends on the motion's history. Between two drive frames the body's vertices (and the pins) move
linearly, `substeps` solver steps per 1/fps; the body mesh is an unmoving triangle-mesh shape of newton whose warp
mesh points and velocities are overwritten and refitted every step.

That last part uses newton internals (``Mesh.mesh``, the shape's collision bounds): pyproject pins newton and
warp-lang. Warp's CPU kernels run on one thread, in a fixed order: a simulation is bit-exact for the same inputs on
one machine (tested), and the frames stage runs one sequence per worker process. Warp's kernel cache lives under
the freecloth cache (`configure_warp_cache`), so only the first run on a machine compiles (~1-2 min).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import FreeclothError
from pipeline.params import SimSpec

if TYPE_CHECKING:
    from pipeline.sources.demo.garments import GarmentRig, GarmentSpec

_kernels: dict[str, Any] = {}


def configure_warp_cache(cache_root: Path | str) -> Path:
    """Put warp's kernel cache under the freecloth cache: ``<cache_root>/warp/<warp version>`` (set before any
    kernel of a module is loaded, it is where that module compiles to and loads from). Returns the folder."""
    from pipeline.body.sdf import warp_module

    wp = warp_module()
    path = Path(cache_root).expanduser() / "warp" / str(wp.config.version)
    path.mkdir(parents=True, exist_ok=True)
    wp.config.kernel_cache_dir = str(path)
    return path


def _warp_kernels() -> Any:
    """warp and two small kernels: linear interpolation of points (with their velocity) and of pinned particles."""
    from pipeline.body.sdf import warp_module

    wp = warp_module()
    if not _kernels:

        @wp.kernel(enable_backward=False)
        def lerp_points(
            a: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
            b: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
            alpha: float,
            inv_duration: float,
            points: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
            velocities: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
        ):
            i = wp.tid()
            points[i] = a[i] + alpha * (b[i] - a[i])
            velocities[i] = (b[i] - a[i]) * inv_duration

        @wp.kernel(enable_backward=False)
        def set_pins(
            ids: wp.array(dtype=wp.int32),  # type: ignore[valid-type]
            a: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
            b: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
            alpha: float,
            inv_duration: float,
            q: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
            qd: wp.array(dtype=wp.vec3),  # type: ignore[valid-type]
        ):
            i = wp.tid()
            q[ids[i]] = a[i] + alpha * (b[i] - a[i])
            qd[ids[i]] = (b[i] - a[i]) * inv_duration

        _kernels.update(lerp=lerp_points, pins=set_pins)
    return wp


# --------------------------------------------------------------------------------------------------------------------
# The garment's rest shape and attachment


@dataclass(frozen=True)
class ClothRest:
    """The simulated garment's rest state: vertices (R * C, 3) float32 grid (row-major, row 0 = waist, as
    `LooseGarment`), faces (Fc, 3) int32 outward, rows, cols; pinned (C,) int32 the waist row; pin_vertex (C,) int32
    nearest body vertex of each pin; pin_local (C, 3) float64 the pins in those vertices' rest frames (inverse of
    their LBS transforms at the rest pose)."""

    vertices: np.ndarray
    faces: np.ndarray
    rows: int
    cols: int
    pinned: np.ndarray
    pin_vertex: np.ndarray
    pin_local: np.ndarray

    def pins(self, transforms: np.ndarray) -> np.ndarray:
        """Pin positions for per-vertex LBS transforms (V, 4, 4) of a pose -> (C, 3) float64."""
        t = np.asarray(transforms, dtype=np.float64)[self.pin_vertex]
        return np.einsum("nij,nj->ni", t[:, :3, :3], self.pin_local) + t[:, :3, 3]


def cloth_rest(rig: GarmentRig, rest_vertices: np.ndarray, rest_transforms: np.ndarray, spec: GarmentSpec) -> ClothRest:
    """The rest shape of the simulated garment: the procedural garment of `spec` at the simulation's resolution on the
    rest-pose body (rest_vertices (V, 3), rest_transforms (V, 4, 4)), without its waistband."""
    from scipy.spatial import cKDTree

    from pipeline.sources.demo.garments import build_loose_garment

    sim = spec.sim
    g = build_loose_garment(
        rig, rest_vertices, spec.model_copy(update={"columns": sim.columns, "row_spacing": sim.row_spacing})
    )
    n = g.rows * g.cols
    verts = g.vertices[:n].astype(np.float32)
    faces = g.faces[: 2 * (g.rows - 1) * g.cols].astype(np.int32)
    pinned = np.arange(g.cols, dtype=np.int32)
    _, near = cKDTree(np.asarray(rest_vertices, np.float64)).query(verts[pinned].astype(np.float64), k=1)
    inv = np.linalg.inv(np.asarray(rest_transforms, dtype=np.float64)[near])
    local = np.einsum("nij,nj->ni", inv[:, :3, :3], verts[pinned].astype(np.float64)) + inv[:, :3, 3]
    return ClothRest(verts, faces, g.rows, g.cols, pinned, near.astype(np.int32), local)


def closed_garment(vertices: np.ndarray, rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """The garment's volume as a closed mesh: the grid (R * C, 3) with a fan cap on the waist ring and on the hem ring
    (to each ring's centroid). -> vertices (R * C + 2, 3) float32, faces (F, 3) int32 outward."""
    v = np.asarray(vertices, dtype=np.float32)
    from pipeline.sources.demo.garments import _grid_faces

    sheet = _grid_faces(rows, cols)[: 2 * (rows - 1) * cols]
    top_c, hem_c = len(v), len(v) + 1
    j = np.arange(cols)
    waist = np.stack([np.full(cols, top_c), j, (j + 1) % cols], axis=1)  # facing up (columns run anticlockwise)
    hem_row = (rows - 1) * cols
    hem = np.stack([np.full(cols, hem_c), hem_row + (j + 1) % cols, hem_row + j], axis=1)  # facing down
    centres = np.stack([v[:cols].mean(axis=0), v[hem_row:].mean(axis=0)])
    return np.concatenate([v, centres]).astype(np.float32), np.concatenate([sheet, waist, hem]).astype(np.int32)


# --------------------------------------------------------------------------------------------------------------------
# Drives: what the body does, frame by frame


def smoothstep(t: np.ndarray | float) -> np.ndarray:
    """3 t^2 - 2 t^3 on [0, 1] (zero velocity at both ends)."""
    x = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def interpolate_poses(pose_a: np.ndarray, pose_b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per-bone slerp between two pose vectors (axis-angle per bone, root translation last), linear in the
    translation. pose_a, pose_b: (P,); t: (K,) in [0, 1] -> (K, P) float32."""
    a = np.asarray(pose_a, dtype=np.float64)
    b = np.asarray(pose_b, dtype=np.float64)
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    ra, rb = Rotation.from_rotvec(a[:-3].reshape(-1, 3)), Rotation.from_rotvec(b[:-3].reshape(-1, 3))
    rel = (ra.inv() * rb).as_rotvec()  # (J, 3)
    out = np.empty((len(t), len(a)))
    for k, tk in enumerate(t):
        out[k, :-3] = (ra * Rotation.from_rotvec(tk * rel)).as_rotvec().reshape(-1)
        out[k, -3:] = a[-3:] + tk * (b[-3:] - a[-3:])
    return out.astype(np.float32)


@dataclass(frozen=True)
class Drive:
    """A body motion for the simulator: poses (D, P) float32 at the drive frames, durations (D,) float64 seconds from
    the previous drive frame to each one (the first from the draped rest state), kept (K,) int64 the drive frames that
    are the sequence's output frames, in order."""

    poses: np.ndarray
    durations: np.ndarray
    kept: np.ndarray


def _blend(rest: np.ndarray, target: np.ndarray, seconds: float, fps: float) -> np.ndarray:
    """Drive poses from the rest pose to `target` over `seconds` (smoothstep, the last one == target)."""
    n = round(seconds * fps)
    if n <= 0:
        return np.zeros((0, len(rest)), np.float32)
    return interpolate_poses(rest, target, smoothstep(np.arange(1, n + 1) / n))


def sequence_drive(kind: str, kept_poses: np.ndarray, rest_pose: np.ndarray, sim: SimSpec) -> Drive:
    """The drive of one pose sequence (kind 'rest' | 'walk' | 'random') whose output frames are `kept_poses` (K, P).

    rest: the kept frames follow each other at 1/fps at the rest pose. walk: blend from rest to the first gait frame
    over blend_s, `walk_warmup_cycles` unrecorded cycles, then the recorded cycle, each frame lasting walk_period_s / K.
    random: from rest (or the previous kept pose) to each kept pose over move_s, then hold_s at it; the frame at the
    end of the hold is kept (the cloth still carries the motion that led there).
    """
    fps = float(sim.fps)
    kept_poses = np.asarray(kept_poses, dtype=np.float32)
    k = len(kept_poses)
    rest = np.asarray(rest_pose, dtype=np.float32)
    poses: list[np.ndarray] = []
    durs: list[np.ndarray] = []
    kept: list[int] = []

    def add(p: np.ndarray, dt: float, keep: bool = False) -> None:
        p = np.atleast_2d(p)
        poses.append(p)
        durs.append(np.full(len(p), dt))
        if keep:
            kept.append(sum(len(x) for x in poses) - 1)

    if kind == "rest":
        for i in range(k):
            add(kept_poses[i], 1.0 / fps, keep=True)
    elif kind == "walk":
        add(_blend(rest, kept_poses[0], sim.blend_s, fps), 1.0 / fps)
        dt = sim.walk_period_s / k
        for _ in range(sim.walk_warmup_cycles):
            for i in range(k):
                add(kept_poses[(i + 1) % k], dt)
        for i in range(k):
            add(kept_poses[i], dt, keep=True)
    elif kind == "random":
        prev = rest
        n_hold = round(sim.hold_s * fps)
        for i in range(k):
            move = _blend(prev, kept_poses[i], sim.move_s, fps)
            add(move if len(move) else kept_poses[i][None], 1.0 / fps, keep=n_hold == 0)
            for h in range(n_hold):
                add(kept_poses[i], 1.0 / fps, keep=h == n_hold - 1)
            prev = kept_poses[i]
    else:
        raise FreeclothError(f"simulated garment: pose sequence kind {kind!r} has no drive (rest, walk, random)")
    p = np.concatenate(poses).astype(np.float32)
    return Drive(p, np.concatenate(durs).astype(np.float64), np.asarray(kept, dtype=np.int64))


# --------------------------------------------------------------------------------------------------------------------
# The simulator


class ClothSim:
    """One cloth (a ClothRest) on one moving body mesh (body_faces (F, 3), starting at body_vertices (V, 3)).

    `advance(body_to, pins_to, duration)` moves the body and the pins linearly from where they are to the new
    positions over `duration` seconds in round(duration * fps * substeps) solver steps. `positions` / `velocities`:
    the cloth state (Vc, 3) float32; `set_state` restores one (e.g. the draped state)."""

    def __init__(self, rest: ClothRest, body_vertices: np.ndarray, body_faces: np.ndarray, sim: SimSpec) -> None:
        wp = _warp_kernels()
        import newton

        self.sim = sim
        self.rest = rest
        builder = newton.ModelBuilder(gravity=(0.0, 0.0, -9.81))
        builder.add_cloth_mesh(
            pos=wp.vec3(0.0, 0.0, 0.0),
            rot=wp.quat_identity(),
            scale=1.0,
            vel=wp.vec3(0.0, 0.0, 0.0),
            vertices=[wp.vec3(*p) for p in rest.vertices.tolist()],
            indices=rest.faces.reshape(-1).tolist(),
            density=sim.density,
            tri_ke=sim.stretch_stiffness,
            tri_ka=sim.stretch_stiffness,
            tri_kd=sim.stretch_damping,
            edge_ke=sim.bend_stiffness,
            edge_kd=sim.bend_damping,
            particle_radius=sim.particle_radius,
        )
        body = np.ascontiguousarray(body_vertices, dtype=np.float32)
        self._mesh = newton.Mesh(
            body, np.asarray(body_faces, np.int32).reshape(-1), compute_inertia=False, enable_surface_velocity=True
        )
        shape = builder.add_shape_mesh(-1, mesh=self._mesh)
        builder.color(include_bending=True)
        model = builder.finalize(device="cpu")
        flags = model.particle_flags.numpy()
        flags[rest.pinned] &= ~np.int32(int(newton.ParticleFlags.ACTIVE))
        model.particle_flags.assign(flags)
        model.soft_contact_ke = sim.contact_stiffness
        model.soft_contact_kd = sim.contact_damping
        model.soft_contact_mu = sim.friction
        # The shape's collision bounds come from the rest mesh: widen them to any pose (the body never travels far).
        for arr, delta in ((model.shape_collision_aabb_lower, -1.0), (model.shape_collision_aabb_upper, 1.0)):
            a = arr.numpy()
            a[shape] += delta
            arr.assign(a)
        r = model.shape_collision_radius.numpy()
        r[shape] += 1.0
        model.shape_collision_radius.assign(r)
        self.model = model
        self._pipe = newton.CollisionPipeline(model, soft_contact_gap=sim.contact_gap)
        self._contacts = self._pipe.contacts()
        extra: dict[str, Any] = {}
        if sim.self_contact:
            extra = dict(
                particle_enable_self_contact=True,
                particle_self_contact_margin=sim.self_contact_margin,
                particle_self_contact_gap=sim.self_contact_gap,
            )
        self._solver = newton.solvers.SolverVBD(model, iterations=sim.iterations, **extra)
        self._s0, self._s1 = model.state(), model.state()
        self._control = model.control()
        self._body = wp.array(body, dtype=wp.vec3, device="cpu")
        self._pins = wp.array(rest.vertices[rest.pinned], dtype=wp.vec3, device="cpu")
        self._pin_ids = wp.array(rest.pinned, dtype=wp.int32, device="cpu")
        self.steps = 0

    @property
    def positions(self) -> np.ndarray:
        return self._s0.particle_q.numpy().astype(np.float32)

    @property
    def velocities(self) -> np.ndarray:
        return self._s0.particle_qd.numpy().astype(np.float32)

    def set_state(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        """Restore a cloth state ((Vc, 3) each; the pins included)."""
        self._s0.particle_q.assign(np.ascontiguousarray(positions, dtype=np.float32))
        self._s0.particle_qd.assign(np.ascontiguousarray(velocities, dtype=np.float32))
        self._pins.assign(np.ascontiguousarray(positions, dtype=np.float32)[self.rest.pinned])

    def set_body(self, body_vertices: np.ndarray) -> None:
        """Place the body (V, 3) without motion (e.g. back at the rest pose for a new sequence)."""
        self._body.assign(np.ascontiguousarray(body_vertices, dtype=np.float32))
        self._mesh.mesh.points.assign(self._body)
        self._mesh.mesh.velocities.zero_()
        self._mesh.mesh.refit()

    def advance(self, body_to: np.ndarray, pins_to: np.ndarray, duration: float) -> None:
        """Move body and pins linearly to the given positions over `duration` s and simulate meanwhile."""
        import warp as wp

        n = max(1, round(duration * self.sim.fps * self.sim.substeps))
        dt = duration / n
        target = wp.array(np.ascontiguousarray(body_to, dtype=np.float32), dtype=wp.vec3, device="cpu")
        pins_b = wp.array(np.ascontiguousarray(pins_to, dtype=np.float32), dtype=wp.vec3, device="cpu")
        mesh = self._mesh.mesh
        inv = 1.0 / duration
        for k in range(n):
            alpha = (k + 1) / n
            wp.launch(
                _kernels["lerp"],
                dim=len(target),
                inputs=[self._body, target, alpha, inv],
                outputs=[mesh.points, mesh.velocities],
                device="cpu",
            )
            mesh.refit()
            wp.launch(
                _kernels["pins"],
                dim=len(pins_b),
                inputs=[self._pin_ids, self._pins, pins_b, alpha, inv],
                outputs=[self._s0.particle_q, self._s0.particle_qd],
                device="cpu",
            )
            self._pipe.collide(self._s0, self._contacts)
            self._solver.step(self._s0, self._s1, self._control, self._contacts, dt)
            self._s0, self._s1 = self._s1, self._s0
        self._body.assign(target)
        self._pins.assign(pins_b)
        self.steps += n


def drape(sim: ClothSim, body_vertices: np.ndarray, pins: np.ndarray, seconds: float) -> None:
    """Let the cloth settle at a fixed body pose for `seconds` (in 1/fps frames)."""
    for _ in range(round(seconds * sim.sim.fps)):
        sim.advance(body_vertices, pins, 1.0 / sim.sim.fps)


def run_drive(
    sim: ClothSim,
    drive: Drive,
    pose_fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    on_kept: Callable[[int, np.ndarray], None] | None = None,
) -> np.ndarray:
    """Simulate a drive from the simulator's current state. pose_fn(pose (P,)) -> (posed vertices (V, 3), LBS
    transforms (V, 4, 4)). Returns the cloth positions at the kept frames (K, Vc, 3) float32; on_kept(i, positions)
    is called as each is reached."""
    out = np.zeros((len(drive.kept), len(sim.rest.vertices), 3), dtype=np.float32)
    kept = {int(d): i for i, d in enumerate(drive.kept)}
    for d, (pose, dur) in enumerate(zip(drive.poses, drive.durations, strict=True)):
        verts, transforms = pose_fn(pose)
        sim.advance(verts, sim.rest.pins(transforms), float(dur))
        if d in kept:
            pos = sim.positions
            out[kept[d]] = pos
            if on_kept is not None:
                on_kept(kept[d], pos)
    return out


def hem_rms(a: np.ndarray, b: np.ndarray, rest: ClothRest, hem_rows: int = 1) -> float:
    """RMS distance (m) between two states of one cloth (Vc, 3) over its lowest `hem_rows` rows."""
    idx = np.arange((rest.rows - hem_rows) * rest.cols, rest.rows * rest.cols)
    d = np.asarray(a, np.float64)[idx] - np.asarray(b, np.float64)[idx]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


__all__ = [
    "ClothRest",
    "ClothSim",
    "Drive",
    "closed_garment",
    "cloth_rest",
    "configure_warp_cache",
    "drape",
    "hem_rms",
    "interpolate_poses",
    "run_drive",
    "sequence_drive",
    "smoothstep",
]
