"""A small analytic scene with exact ground truth (a tube body in a flared skirt) for unit tests of the
render / segment / cutmap stages."""

from __future__ import annotations

import numpy as np

from pipeline.body.parts import LEG_PARTS, UNCLOTHED_PARTS, Part
from pipeline.labels import DEFORMED, GENERATED, UNCLOTHED

# --------------------------------------------------------------------------------------------------------------------
# A synthetic scene with exact ground truth (tests, benchmarks)


def _tube(
    a: np.ndarray,
    b: np.ndarray,
    radii: np.ndarray,
    t_rings: np.ndarray,
    n_theta: int,
    tile: tuple[float, float, float, float],
    caps: tuple[bool, bool] = (True, True),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tube around the segment a -> b: rings at fractions `t_rings` (R,) of radius `radii` (R,), optional flat caps,
    outward (right-hand) faces, and a UV chart in `tile` = (u0, v0, du, dv) (side in the lower 3/4, caps above).
    Returns vertices (V, 3) float64, faces (F, 3) int64, corner_uvs (F, 3, 2) float64."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    e = (b - a) / np.linalg.norm(b - a)
    p = np.cross(e, [1.0, 0.0, 0.0] if abs(e[0]) < 0.9 else [0.0, 1.0, 0.0])
    p /= np.linalg.norm(p)
    q = np.cross(e, p)
    t = np.asarray(t_rings, np.float64)
    r = np.broadcast_to(np.asarray(radii, np.float64), t.shape)
    th = 2.0 * np.pi * np.arange(n_theta) / n_theta
    radial = np.cos(th)[:, None] * p + np.sin(th)[:, None] * q
    verts = (a + t[:, None, None] * (b - a) + r[:, None, None] * radial[None]).reshape(-1, 3)
    u0, v0, du, dv = tile
    nt = len(t)
    i, j = np.meshgrid(np.arange(nt - 1), np.arange(n_theta), indexing="ij")
    i, j = i.reshape(-1), j.reshape(-1)
    jn = (j + 1) % n_theta
    q00, q01, q11, q10 = i * n_theta + j, i * n_theta + jn, (i + 1) * n_theta + jn, (i + 1) * n_theta + j
    uv00 = np.stack([u0 + du * j / n_theta, v0 + 0.75 * dv * t[i]], 1)
    uv01 = np.stack([u0 + du * (j + 1) / n_theta, v0 + 0.75 * dv * t[i]], 1)
    uv11 = np.stack([u0 + du * (j + 1) / n_theta, v0 + 0.75 * dv * t[i + 1]], 1)
    uv10 = np.stack([u0 + du * j / n_theta, v0 + 0.75 * dv * t[i + 1]], 1)
    faces = [np.stack([q00, q01, q11], 1), np.stack([q00, q11, q10], 1)]
    uvs = [np.stack([uv00, uv01, uv11], 1), np.stack([uv00, uv11, uv10], 1)]
    for end, (on, ring) in enumerate(zip(caps, (0, nt - 1), strict=True)):
        if not on:
            continue
        centre = len(verts)
        verts = np.concatenate([verts, (a + t[ring] * (b - a))[None]])
        jj = np.arange(n_theta)
        tri = np.stack([np.full(n_theta, centre), ring * n_theta + jj, ring * n_theta + (jj + 1) % n_theta], 1)
        cu, cv, rr = u0 + du * (0.25 + 0.5 * end), v0 + 0.875 * dv, 0.12 * min(du, dv)
        ang0, ang1 = th, np.roll(th, -1)
        uv = np.stack(
            [
                np.broadcast_to([cu, cv], (n_theta, 2)),
                np.stack([cu + rr * np.cos(ang0), cv + rr * np.sin(ang0)], 1),
                np.stack([cu + rr * np.cos(ang1), cv + rr * np.sin(ang1)], 1),
            ],
            1,
        )
        if end == 0:  # the start cap faces -e
            tri, uv = tri[:, [0, 2, 1]], uv[:, [0, 2, 1]]
        faces.append(tri)
        uvs.append(uv)
    return verts, np.concatenate(faces).astype(np.int64), np.concatenate(uvs)


class SyntheticBody:
    """A capsule-like body (torso, head, two legs, two A-pose arms as tubes), just enough of
    `pipeline.body.model.BodyModel` for `pipeline.body.arrays.build_body_arrays`: canonical_vertices (V, 3) float32,
    faces (F, 3) int32 (several closed, overlapping shells: signed distance by winding number still works), corner_uvs
    (F, 3, 2) float32, vertex_parts (V,) uint8."""

    name = "synthetic"
    pose_dim = 0

    def __init__(self, canonical_vertices: np.ndarray, faces: np.ndarray, corner_uvs: np.ndarray, parts: np.ndarray):
        self.canonical_vertices = canonical_vertices
        self.faces = faces
        self.corner_uvs = corner_uvs
        self.vertex_parts = parts


def synthetic_scene(
    hem_z: float = -0.35, waist_z: float = 0.30, hem_radius: float = 0.26, top_offset: float = 0.007
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """A skirt scene with exact ground truth, in the data contract's units and axes (Z up, facing -Y, left = +X).

    Body: torso tube r = 0.14 m over z in [0, 0.55], head sphere, legs r = 0.065 m at x = +-0.08 over [-0.85, 0]
    (feet: the lowest 8 cm; upper/lower legs split at z = -0.42), arms hanging outwards (hands: the last 7 cm).
    Scan: visible skin (head, arms, legs below the hem, foot soles) + a near-body top (torso offset by `top_offset`
    above the waist, with a shoulder cap) + a frustum skirt from the waist (r = torso + 5 mm) to `hem_z`
    (`hem_radius`). GT per body point: generated inside the skirt's z range on torso and legs, unclothed for
    head/hands/feet/arms outside the top and bare legs, deformed under the top.

    Returns (body arrays as `pipeline.body.arrays.build_body_arrays`, frame {pose (0,), posed_vertices,
    vertex_transforms (identity), scan_vertices, scan_faces, scan_face_label (0 skin / 1 top / 2 skirt), scan_points,
    scan_normals, scan_label, bp_gt_label, clearance ()}).
    """
    from pipeline.body.arrays import build_body_arrays
    from pipeline.body.geometry import sample_surface

    body_model = _synthetic_body(hem_z, waist_z)
    body = build_body_arrays(body_model, 256)
    V, F = body_model.canonical_vertices, body_model.faces
    scan_v, scan_f, scan_face_label = _synthetic_scan(
        V, F, body_model.vertex_parts, hem_z, waist_z, hem_radius, top_offset
    )
    samples = sample_surface(scan_v, scan_f, 20000, np.random.default_rng(0))
    frame = {
        "pose": np.zeros(0, dtype=np.float32),
        "posed_vertices": V.copy(),
        "vertex_transforms": np.broadcast_to(np.eye(4, dtype=np.float32), (len(V), 4, 4)).copy(),
        "scan_vertices": scan_v,
        "scan_faces": scan_f,
        "scan_face_label": scan_face_label,
        "scan_points": samples.points,
        "scan_normals": samples.normals,
        "scan_label": scan_face_label[samples.face],
        "bp_gt_label": _synthetic_gt(body, hem_z, waist_z),
        "clearance": np.asarray(hem_radius - _TORSO_R, dtype=np.float32),
    }
    return body, frame


_TORSO_R = 0.14


def _synthetic_body(hem_z: float, waist_z: float) -> SyntheticBody:
    """The tube body of `synthetic_scene` (the legs have rings at the hem and the part boundaries)."""
    torso_r, leg_r, leg_x, arm_r = _TORSO_R, 0.065, 0.08, 0.04
    pieces: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []  # verts, faces, uvs, vertex part

    def add(v: np.ndarray, f: np.ndarray, uv: np.ndarray, part: np.ndarray) -> None:
        pieces.append((v, f, uv, part))

    # torso (rings include the waist), tile top-left
    tz = np.unique(np.concatenate([np.linspace(0.0, 0.55, 23), [waist_z]]))
    v, f, uv = _tube((0, 0, 0), (0, 0, 0.55), torso_r, tz / 0.55, 64, (0.0, 0.5, 0.5, 0.5))
    add(v, f, uv, np.full(len(v), int(Part.TORSO)))
    # head: a sphere as a tube with varying radius (closed by small caps)
    phi = np.linspace(-0.48 * np.pi, 0.48 * np.pi, 17)
    hc, hr = np.array([0.0, 0.0, 0.64]), 0.1
    zs = hr * np.sin(phi)
    v, f, uv = _tube(
        hc + np.array([0.0, 0.0, zs[0]]),
        hc + np.array([0.0, 0.0, zs[-1]]),
        hr * np.cos(phi),
        (zs - zs[0]) / (zs[-1] - zs[0]),
        32,
        (0.0, 0.0, 0.25, 0.5),
    )
    add(v, f, uv, np.full(len(v), int(Part.HEAD)))
    # legs
    lz = np.unique(np.concatenate([np.linspace(-0.85, 0.0, 35), [hem_z, -0.42, -0.77]]))
    for side, x, tile in ((1, leg_x, (0.5, 0.5, 0.25, 0.5)), (-1, -leg_x, (0.75, 0.5, 0.25, 0.5))):
        v, f, uv = _tube((x, 0, -0.85), (x, 0, 0.0), leg_r, (lz + 0.85) / 0.85, 32, tile)
        z = v[:, 2]
        upper, lower, foot = (
            (Part.UPPERLEG_L, Part.LOWERLEG_L, Part.FOOT_L)
            if side > 0
            else (Part.UPPERLEG_R, Part.LOWERLEG_R, Part.FOOT_R)
        )
        part = np.where(z > -0.42, int(upper), np.where(z > -0.77, int(lower), int(foot)))
        add(v, f, uv, part)
    # bare arms beside the torso (not touching the top), down and outwards
    for side, tile in ((1, (0.25, 0.0, 0.125, 0.5)), (-1, (0.375, 0.0, 0.125, 0.5))):
        a = np.array([side * 0.195, 0.0, 0.50])
        b = np.array([side * 0.33, 0.0, 0.04])
        t = np.linspace(0.0, 1.0, 21)
        v, f, uv = _tube(a, b, arm_r, t, 24, tile)
        along = (v - a) @ (b - a) / np.sum((b - a) ** 2)
        arm, hand = (Part.ARM_L, Part.HAND_L) if side > 0 else (Part.ARM_R, Part.HAND_R)
        add(v, f, uv, np.where(along > 1.0 - 0.07 / np.linalg.norm(b - a), int(hand), int(arm)))

    verts, faces, uvs, parts, offset = [], [], [], [], 0
    for v, f, uv, part in pieces:
        verts.append(v)
        faces.append(f + offset)
        uvs.append(uv)
        parts.append(part)
        offset += len(v)
    V = np.concatenate(verts).astype(np.float32)
    F = np.concatenate(faces).astype(np.int32)
    return SyntheticBody(V, F, np.concatenate(uvs).astype(np.float32), np.concatenate(parts).astype(np.uint8))


def _synthetic_scan(
    V: np.ndarray,
    F: np.ndarray,
    vertex_parts: np.ndarray,
    hem_z: float,
    waist_z: float,
    hem_radius: float,
    top_offset: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The scan of `synthetic_scene`: (vertices (Vs, 3) float32, faces (Fs, 3) int32, face labels (Fs,) uint8)."""
    torso_r = _TORSO_R
    vf = V[F].astype(np.float64)
    cz = vf[..., 2].mean(axis=1)
    fpart = np.asarray(vertex_parts)[F[:, 0]].astype(np.int64)
    is_leg = np.isin(fpart, [int(p) for p in (*LEG_PARTS, Part.FOOT_L, Part.FOOT_R)])
    is_arm = np.isin(fpart, [int(p) for p in (Part.ARM_L, Part.ARM_R, Part.HAND_L, Part.HAND_R)])
    skin_face = (
        (fpart == int(Part.HEAD)) & (cz > 0.55 + top_offset)
        | is_leg & (vf[..., 2].max(axis=1) <= hem_z + 1e-6)
        | is_arm
    )
    parts_v, parts_f, parts_l = [V.astype(np.float64)], [F[skin_face].astype(np.int64)], [np.zeros(skin_face.sum())]
    n_off = len(V)
    top_z = np.linspace(waist_z, 0.55 + top_offset, 12)
    tv, tf, _ = _tube(
        (0, 0, 0),
        (0, 0, 0.55 + top_offset),
        torso_r + top_offset,
        top_z / (0.55 + top_offset),
        64,
        (0, 0, 1, 1),
        caps=(False, True),
    )
    parts_v.append(tv)
    parts_f.append(tf + n_off)
    parts_l.append(np.ones(len(tf)))
    n_off += len(tv)
    sz = np.linspace(0.0, 1.0, 40)
    sr = torso_r + 0.005 + (hem_radius - torso_r - 0.005) * sz
    sv, sf, _ = _tube((0, 0, waist_z), (0, 0, hem_z), sr, sz, 96, (0, 0, 1, 1), caps=(False, False))
    parts_v.append(sv)
    parts_f.append(sf + n_off)
    parts_l.append(np.full(len(sf), 2))
    scan_v = np.concatenate(parts_v).astype(np.float32)
    scan_f = np.concatenate(parts_f).astype(np.int32)
    used = np.unique(scan_f)
    remap = np.full(len(scan_v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    scan_v, scan_f = scan_v[used], remap[scan_f].astype(np.int32)
    scan_face_label = np.concatenate(parts_l).astype(np.uint8)
    return scan_v, scan_f, scan_face_label


def _synthetic_gt(body: dict[str, np.ndarray], hem_z: float, waist_z: float) -> np.ndarray:
    """GT label per body point of `synthetic_scene`. -> (N,) uint8."""
    bp = body["bp_canonical"].astype(np.float64)
    part = body["bp_part"].astype(np.int64)
    torso_or_leg = np.isin(part, [int(Part.TORSO), *(int(p) for p in LEG_PARTS)])
    gt = np.full(len(bp), DEFORMED, dtype=np.uint8)
    under_skirt = torso_or_leg & (bp[:, 2] < waist_z) & (bp[:, 2] > hem_z)
    bare_leg = np.isin(part, [int(p) for p in LEG_PARTS]) & (bp[:, 2] <= hem_z)
    bare_arm = np.isin(part, [int(Part.ARM_L), int(Part.ARM_R)])
    gt[under_skirt] = GENERATED
    gt[bare_leg | bare_arm] = UNCLOTHED
    gt[np.isin(part, sorted(int(p) for p in UNCLOTHED_PARTS))] = UNCLOTHED
    return gt
