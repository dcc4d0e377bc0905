"""The hybrid FreeCloth model: branch layout against the cut map, exact unclothed/deformed geometry, LBS-free
generation, the flip augmentation, the deform-only ablation, FPS at evaluation, parameter counts.

Until the lead's `demo_shards` fixture exists these tests run on a small *synthetic* shards artifact written here:
the real anny body (session fixture `body_model`) posed by a few leg swings, body points from a coarse UV raster,
a cut map "head/hands/feet unclothed, upper legs generated, rest deformed", and a GT scan made of the offset posed
body plus a pose-following cone skirt.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from model.net import ops
from model.net.config import ModelConfig
from model.net.counts import parameter_counts
from model.net.freecloth import DEFORMED, FLIP_SWAP, GENERATED, UNCLOTHED, FreeCloth, SubjectConstants, flip_condition
from model.train.data import TRAIN_COLUMNS, FrameDataset, collate
from pipeline.body.geometry import sample_surface, vertex_normals
from pipeline.body.parts import LEG_PARTS, UNCLOTHED_PARTS, Part, point_parts
from pipeline.body.points import interpolate, point_normals, point_transforms, rasterize_uv
from pipeline.errors import ArtifactError
from pipeline.io import save_npz, write_json
from pipeline.stages.shards import leg_condition_ids, leg_condition_pool, write_split

SYNTH_SUBJECT = "synthetic-skirt"


# ------------------------------------------------------------------------------------------ synthetic shards


def _leg_pose(body, phase: float, amp: float) -> np.ndarray:  # type: ignore[no-untyped-def]
    """A walk-like leg swing (axis-angle about +X, world axes) and a little knee bend."""
    s = math.sin(phase)
    return body.pose_vector(
        {
            "upperleg01.L": (-amp * s, 0.0, 0.0),
            "upperleg01.R": (amp * s, 0.0, 0.0),
            "lowerleg01.L": (0.5 * amp * (1 + s), 0.0, 0.0),
            "lowerleg01.R": (0.5 * amp * (1 - s), 0.0, 0.0),
        }
    )


def _skirt(verts: np.ndarray, parts: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A cone skirt from the hips to above the knees that follows the legs: points (n, 3), unit normals (n, 3)."""
    upper = np.isin(parts, [Part.UPPERLEG_L, Part.UPPERLEG_R])
    lower = np.isin(parts, [Part.LOWERLEG_L, Part.LOWERLEG_R])
    top = verts[upper][verts[upper][:, 2] > np.quantile(verts[upper][:, 2], 0.9)].mean(0)
    knee = verts[lower][verts[lower][:, 2] > np.quantile(verts[lower][:, 2], 0.9)].mean(0)
    axis = knee - top
    theta = rng.uniform(0, 2 * np.pi, n)
    s = rng.uniform(0, 0.8, n)
    radius = 0.17 + 0.08 * s
    ring = np.stack([np.cos(theta), 0.8 * np.sin(theta), np.zeros(n)], 1)
    pts = top + s[:, None] * axis + radius[:, None] * ring
    nrm = np.stack([np.cos(theta), np.sin(theta) / 0.8, np.zeros(n)], 1)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return pts.astype(np.float32), nrm.astype(np.float32)


def write_synthetic_shards(
    root: Path,
    body,  # type: ignore[no-untyped-def]
    n_train: int = 6,
    n_test: int = 2,
    uv_resolution: int = 48,
    scan_points: int = 1200,
    leg_samples: int = 48,
    seed: int = 0,
) -> Path:
    """Write a small `shards`-artifact-shaped directory (subject.npz, subject.json, train/, test/) for `body`.

    Returns `root`. Deterministic for a given seed.
    """
    root.mkdir(parents=True, exist_ok=True)
    canonical = np.asarray(body.canonical_vertices, np.float32)
    faces = np.asarray(body.faces, np.int32)
    vparts = np.asarray(body.vertex_parts, np.uint8)
    bp = rasterize_uv(body.corner_uvs, uv_resolution)
    bp_part = point_parts(vparts, faces, bp.face, bp.bary)
    cut = np.ones(len(bp), np.uint8)
    cut[np.isin(bp_part, [int(p) for p in UNCLOTHED_PARTS])] = 0
    cut[np.isin(bp_part, [Part.UPPERLEG_L, Part.UPPERLEG_R])] = 2
    skirt_face = np.isin(vparts[faces], [Part.UPPERLEG_L, Part.UPPERLEG_R]).any(axis=1)  # under the skirt
    pool_face, pool_bary = leg_condition_pool(canonical, faces, vparts, leg_samples, n_sets=4, seed=seed)

    save_npz(
        root / "subject.npz",
        canonical_vertices=canonical,
        faces=faces,
        vertex_normals=vertex_normals(canonical, faces),
        vertex_parts=vparts,
        bp_face=bp.face.astype(np.int32),
        bp_bary=bp.bary.astype(np.float32),
        bp_canonical=interpolate(canonical, faces, bp).astype(np.float32),
        bp_normal=point_normals(canonical, faces, bp),
        bp_part=bp_part,
        cutmap=cut,
        leg_ids=leg_condition_ids(bp_part, leg_samples, seed=seed),
        leg_pool_face=pool_face,
        leg_pool_bary=pool_bary,
    )
    counts = {str(k): int((cut == k).sum()) for k in (0, 1, 2)}
    write_json(root / "subject.json", {"subject": SYNTH_SUBJECT, "cutmap_key": f"synthetic-{seed}", "counts": counts})
    n_skirt = scan_points // 3

    def arrays(rec: dict) -> dict[str, np.ndarray]:
        rng = np.random.default_rng((seed, rec["id"]))
        pose = _leg_pose(body, rec["phase"], 0.35)
        verts, transforms = body.pose_batch(pose[None])
        verts, transforms = verts[0], transforms[0]
        t_bp = point_transforms(transforms, faces, bp, canonical)
        surf = sample_surface(verts, faces[~skirt_face], scan_points - n_skirt, rng, smooth_normals=True)
        skirt_xyz, skirt_n = _skirt(verts, vparts, n_skirt, rng)
        scan_xyz = np.concatenate([surf.points + 0.004 * surf.normals, skirt_xyz])
        scan_n = np.concatenate([surf.normals, skirt_n])
        return {
            "pose": pose,
            "body_xyz": interpolate(verts, faces, bp).astype(np.float32),
            "body_normal": point_normals(verts, faces, bp),
            "body_transform": t_bp,
            "body_gt_label": cut,
            "verts_xyz": verts,
            "verts_transform": transforms,
            "scan_xyz": scan_xyz.astype(np.float32),
            "scan_normal": scan_n.astype(np.float32),
            "scan_label": np.r_[np.ones(len(surf.points)), np.full(n_skirt, 2)].astype(np.uint8),
        }

    rng = np.random.default_rng(seed)
    for split, n in (("train", n_train), ("test", n_test)):
        base = 0 if split == "train" else 100
        recs = [
            {"id": base + i, "sequence": "swing", "phase": float(2 * np.pi * i / max(n, 1) + rng.uniform(0, 0.3))}
            for i in range(n)
        ]
        write_split(root, split, SYNTH_SUBJECT, recs, arrays, frames_per_shard=4)
    return root


_SESSION_SHARDS: dict[str, Path] = {}


def session_synthetic_shards(tmp_path_factory: pytest.TempPathFactory, body) -> Path:  # type: ignore[no-untyped-def]
    """The synthetic shards of this test session, written once (shared with tests/test_train.py). Read-only."""
    if "default" not in _SESSION_SHARDS:
        _SESSION_SHARDS["default"] = write_synthetic_shards(tmp_path_factory.mktemp("synthetic") / "shards", body)
    return _SESSION_SHARDS["default"]


@pytest.fixture(scope="session")
def synthetic_shards(tmp_path_factory: pytest.TempPathFactory, body_model) -> Path:  # type: ignore[no-untyped-def]
    return session_synthetic_shards(tmp_path_factory, body_model)


# ------------------------------------------------------------------------------------------------- helpers
@pytest.fixture(autouse=True)
def _no_grad() -> object:
    """Forward passes here need no autograd (the one gradient check enables it locally)."""
    with torch.no_grad():
        yield


def _batch(root: Path, ids: list[int], split: str = "train") -> dict[str, torch.Tensor]:
    ds = FrameDataset(root, split, TRAIN_COLUMNS)
    return collate([ds[i] for i in ids])


def _model(root: Path, deform_only: bool = False, seed: int = 0) -> FreeCloth:
    torch.manual_seed(seed)
    return FreeCloth(ModelConfig.tiny(), SubjectConstants.load(root), deform_only=deform_only).eval()


def _zero_residual_head(model: FreeCloth) -> None:
    last = model.decoder.residual_head[-1].linear
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)


# --------------------------------------------------------------------------------------------------- tests


def test_forward_shapes_and_branch_counts_match_the_cut_map(synthetic_shards: Path) -> None:
    consts = SubjectConstants.load(synthetic_shards)
    model = _model(synthetic_shards)
    batch = _batch(synthetic_shards, [0, 1])
    out = model(batch["verts_xyz"], batch["verts_transform"])
    counts = consts.counts()
    n_gen = ModelConfig.tiny().generator.n_points
    m = counts["unclothed"] + counts["deformed"] + n_gen
    assert out.points.shape == out.normals.shape == (2, m, 3)
    assert out.branch.shape == (m,)
    assert int((out.branch == UNCLOTHED).sum()) == counts["unclothed"] > 0
    assert int((out.branch == DEFORMED).sum()) == counts["deformed"] > 0
    assert int((out.branch == GENERATED).sum()) == n_gen
    assert model.branch_counts() == {
        "unclothed": counts["unclothed"],
        "deformed": counts["deformed"],
        "generated": n_gen,
    }
    # branch order: unclothed, deformed, generated
    assert torch.equal(out.branch, out.branch.sort().values)
    assert out.residuals.shape == (2, consts.n_points, 3)
    assert out.generated.shape == (2, n_gen, 3)
    torch.testing.assert_close(out.normals.norm(dim=-1), torch.ones(2, m), atol=1e-5, rtol=0)
    assert torch.isfinite(out.points).all()
    # residuals are exactly zero outside the deformed region
    not_deformed = consts.cutmap != DEFORMED
    assert torch.count_nonzero(out.residuals[:, not_deformed]) == 0
    assert torch.count_nonzero(out.residuals[:, ~not_deformed]) > 0


def test_unclothed_points_equal_the_posed_body_points(synthetic_shards: Path) -> None:
    consts = SubjectConstants.load(synthetic_shards)
    model = _model(synthetic_shards)
    ds = FrameDataset(synthetic_shards, "train")  # all columns: body_xyz is the posed mesh point (bary blend)
    items = [ds[i] for i in (0, 3)]
    batch = collate(items)
    out = model(batch["verts_xyz"], batch["verts_transform"])
    unclothed = out.branch_points(UNCLOTHED)
    idx = torch.nonzero(consts.cutmap == UNCLOTHED).flatten()
    # independent reference in float64 numpy: the barycentric blend of the posed vertices
    faces = consts.faces.numpy()
    corners = faces[consts.bp_face.numpy()[idx.numpy()]]
    bary = consts.bp_bary.numpy()[idx.numpy()].astype(np.float64)
    for b, item in enumerate(items):
        ref = (item["verts_xyz"][corners].astype(np.float64) * bary[..., None]).sum(1)
        np.testing.assert_allclose(unclothed[b].numpy(), ref, atol=1e-6, rtol=0)
        np.testing.assert_allclose(unclothed[b].numpy(), item["body_xyz"][idx.numpy()], atol=1e-6, rtol=0)
    # bit-exact against the model's own blend, and independent of the networks' weights
    other = _model(synthetic_shards, seed=7)
    assert torch.equal(other(batch["verts_xyz"], batch["verts_transform"]).branch_points(UNCLOTHED), unclothed)


def test_deformed_points_with_zero_residual_are_lbs_of_the_canonical_points(synthetic_shards: Path) -> None:
    consts = SubjectConstants.load(synthetic_shards)
    model = _model(synthetic_shards)
    _zero_residual_head(model)
    ds = FrameDataset(synthetic_shards, "train")
    items = [ds[i] for i in (1, 2)]
    batch = collate(items)
    out = model(batch["verts_xyz"], batch["verts_transform"])
    assert torch.count_nonzero(out.residuals) == 0
    deformed = out.branch_points(DEFORMED).double().numpy()
    idx = torch.nonzero(consts.cutmap == DEFORMED).flatten().numpy()
    p_c = consts.bp_canonical.numpy()[idx].astype(np.float64)
    for b, item in enumerate(items):
        # the shards' per-point transforms come from pipeline.body.points.point_transforms (numpy, float64 blend)
        t = item["body_transform"][idx].astype(np.float64)
        ref = np.einsum("nij,nj->ni", t[:, :3, :3], p_c) + t[:, :3, 3]
        np.testing.assert_allclose(deformed[b], ref, atol=2e-6, rtol=0)
    # normals: the rotated canonical normal predicted by the decoder, unit length
    torch.testing.assert_close(out.normals.norm(dim=-1), torch.ones_like(out.normals[..., 0]), atol=1e-5, rtol=0)


def test_deformed_points_follow_the_residual_rotated_by_lbs(synthetic_shards: Path) -> None:
    """x_d − T_i p_c = R_i r_c with the model's own (nonzero) residuals."""
    consts = SubjectConstants.load(synthetic_shards)
    model = _model(synthetic_shards)
    ds = FrameDataset(synthetic_shards, "train")
    item = ds[4]
    batch = collate([item])
    out = model(batch["verts_xyz"], batch["verts_transform"])
    idx = torch.nonzero(consts.cutmap == DEFORMED).flatten().numpy()
    t = item["body_transform"][idx].astype(np.float64)
    p_c = consts.bp_canonical.numpy()[idx].astype(np.float64)
    r_c = out.residuals[0].double().numpy()[idx]
    assert np.abs(r_c).max() > 1e-5
    ref = np.einsum("nij,nj->ni", t[:, :3, :3], p_c + r_c) + t[:, :3, 3]
    np.testing.assert_allclose(out.branch_points(DEFORMED)[0].double().numpy(), ref, atol=2e-6, rtol=0)


def test_generated_points_do_not_use_lbs(synthetic_shards: Path) -> None:
    model = _model(synthetic_shards)
    batch = _batch(synthetic_shards, [0, 2])
    verts, transforms = batch["verts_xyz"], batch["verts_transform"].clone()
    base = model(verts, transforms)
    # (1) scramble the LBS transforms (random rotations + translations), same posed mesh: generated unchanged,
    #     deformed and unclothed normals change
    g = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(*transforms.shape[:2], 3, 3, generator=g))
    scrambled = transforms.clone()
    scrambled[..., :3, :3] = q @ transforms[..., :3, :3]
    scrambled[..., :3, 3] += 0.3 * torch.randn(*transforms.shape[:2], 3, generator=g)
    other = model(verts, scrambled)
    assert torch.equal(other.generated, base.generated)
    assert not torch.allclose(other.branch_points(DEFORMED), base.branch_points(DEFORMED), atol=1e-3)
    # (2) no gradient path from the transforms to the generated points
    with torch.enable_grad():
        t = transforms.clone().requires_grad_(True)
        out = model(verts, t)
        (g_gen,) = torch.autograd.grad(out.generated.sum(), t, allow_unused=True, retain_graph=True)
        (g_def,) = torch.autograd.grad(out.branch_points(DEFORMED).sum(), t)
    assert g_gen is None or torch.count_nonzero(g_gen) == 0
    assert torch.count_nonzero(g_def) > 0
    # (3) but they do follow the posed body: move the leg vertices, the generated points change
    moved = verts.clone()
    moved[..., 0] += 0.05 * torch.sin(3 * verts[..., 2])
    assert float((model(moved, transforms).generated - base.generated).abs().max()) > 1e-5
    with torch.enable_grad():
        v = verts.clone().requires_grad_(True)
        (g_verts,) = torch.autograd.grad(model(v, transforms).generated.square().sum(), v)
    assert torch.count_nonzero(g_verts) > 0


def test_flip_condition_is_an_involution_that_swaps_sides() -> None:
    assert [LEG_PARTS[i] for i in FLIP_SWAP] == [Part.UPPERLEG_R, Part.UPPERLEG_L, Part.LOWERLEG_R, Part.LOWERLEG_L]
    g = torch.Generator().manual_seed(0)
    cond = torch.randn(3, 4, 10, 9, generator=g)
    flip = torch.tensor([True, False, True])
    once = flip_condition(cond, flip)
    assert torch.equal(flip_condition(once, flip), cond)
    assert torch.equal(once[1], cond[1])
    # slot 0 (upper leg L) of a flipped row holds the mirrored upper leg R
    expect = cond[0, 1].clone()
    expect[:, [0, 3, 6]] *= -1
    assert torch.equal(once[0, 0], expect)


def test_flipped_generation_round_trip(synthetic_shards: Path) -> None:
    model = _model(synthetic_shards)
    batch = _batch(synthetic_shards, [0, 1, 2])
    cond = model.condition(batch["verts_xyz"])
    flip = torch.tensor([True, False, True])
    xyz, nrm = model.generate(cond, flip)
    # (a) against a from-scratch reference: mirror + swap, recompute the grouping from the mirrored canonical
    #     points, generate, negate x back
    enc, gen = model.part_encoder, model.generator
    assert enc is not None and gen is not None
    mirrored = flip_condition(cond)
    ref_xyz, ref_nrm = gen(enc(mirrored, recompute_topology=True))
    sign = torch.tensor([-1.0, 1.0, 1.0])
    for b in (0, 2):
        torch.testing.assert_close(xyz[b], ref_xyz[b] * sign, atol=2e-5, rtol=0)
        torch.testing.assert_close(nrm[b], ref_nrm[b] * sign, atol=2e-5, rtol=0)
    plain_xyz, _ = model.generate(cond)
    torch.testing.assert_close(xyz[1], plain_xyz[1], atol=2e-5, rtol=0)
    # (b) a mirror-symmetric body condition (right parts = mirrored left parts): the flipped garment is the mirror
    #     image of the unflipped one
    sym = cond.clone()
    for p, q in enumerate(FLIP_SWAP):
        if q < p:
            sym[:, p] = sym[:, q] * torch.tensor([-1.0, 1, 1, -1, 1, 1, -1, 1, 1])
    assert torch.equal(flip_condition(sym), sym)
    sym_model = FreeCloth(ModelConfig.tiny(), _symmetric_legs(SubjectConstants.load(synthetic_shards))).eval()
    sym = torch.cat([sym_model.condition(batch["verts_xyz"])[..., :3], sym[..., 3:]], dim=-1)
    f_xyz, f_nrm = sym_model.generate(sym, torch.ones(3, dtype=torch.bool))
    u_xyz, u_nrm = sym_model.generate(sym)
    torch.testing.assert_close(f_xyz, u_xyz * sign, atol=2e-5, rtol=0)
    torch.testing.assert_close(f_nrm, u_nrm * sign, atol=2e-5, rtol=0)


def _symmetric_legs(consts: SubjectConstants) -> SubjectConstants:
    """The same subject with right-leg condition points replaced by exact mirrors of the left ones (new body
    points appended), so that the canonical condition is mirror-symmetric too."""
    leg = consts.leg_ids.clone()
    extra_c, extra_face, extra_bary, extra_normal = [], [], [], []
    n = consts.n_points
    for p, q in enumerate(FLIP_SWAP):
        if q < p:
            ids = leg[q]
            extra_c.append(consts.bp_canonical[ids] * torch.tensor([-1.0, 1, 1]))
            extra_face.append(consts.bp_face[ids])
            extra_bary.append(consts.bp_bary[ids])
            extra_normal.append(consts.bp_normal[ids])
            leg[p] = torch.arange(n, n + len(ids))
            n += len(ids)
    return SubjectConstants(
        canonical_vertices=consts.canonical_vertices,
        faces=consts.faces,
        bp_face=torch.cat([consts.bp_face, *extra_face]),
        bp_bary=torch.cat([consts.bp_bary, *extra_bary]),
        bp_canonical=torch.cat([consts.bp_canonical, *extra_c]),
        bp_normal=torch.cat([consts.bp_normal, *extra_normal]),
        cutmap=torch.cat([consts.cutmap, torch.full((n - consts.n_points,), 1)]),
        leg_ids=leg,
    )


def test_flip_in_a_mixed_batch_matches_single_frames(synthetic_shards: Path) -> None:
    model = _model(synthetic_shards)
    batch = _batch(synthetic_shards, [0, 1, 2, 3])
    flip = torch.tensor([True, False, False, True])
    out = model(batch["verts_xyz"], batch["verts_transform"], flip)
    for b in range(4):
        one = model(batch["verts_xyz"][b : b + 1], batch["verts_transform"][b : b + 1], flip[b : b + 1])
        torch.testing.assert_close(one.points[0], out.points[b], atol=2e-5, rtol=0)
    # flipping changes only the generated branch
    plain = model(batch["verts_xyz"], batch["verts_transform"])
    assert torch.equal(plain.points[:, : -model.n_generated], out.points[:, : -model.n_generated])
    assert not torch.allclose(plain.generated[0], out.generated[0], atol=1e-4)


def test_deform_only_has_no_generator(synthetic_shards: Path) -> None:
    consts = SubjectConstants.load(synthetic_shards)
    model = _model(synthetic_shards, deform_only=True)
    assert model.generator is None and model.part_encoder is None
    assert not any(n.startswith(("generator", "part_encoder")) for n, _ in model.named_parameters())
    counts = model.parameter_counts()
    assert counts["generator"] == counts["part_encoder"] == 0
    batch = _batch(synthetic_shards, [0, 1])
    out = model(batch["verts_xyz"], batch["verts_transform"])
    c = consts.counts()
    assert out.points.shape == (2, consts.n_points, 3)
    assert int((out.branch == GENERATED).sum()) == 0
    assert int((out.branch == DEFORMED).sum()) == c["deformed"] + c["generated"]
    # the generated region is deformed: it has residuals
    assert torch.count_nonzero(out.residuals[:, consts.cutmap == GENERATED]) > 0
    full = _model(synthetic_shards)
    assert full.parameter_counts()["total"] > counts["total"]


def test_predict_fps_to_n_points(synthetic_shards: Path) -> None:
    model = _model(synthetic_shards).train()
    batch = _batch(synthetic_shards, [0, 1], split="test")
    full = model.predict(batch["verts_xyz"], batch["verts_transform"])
    assert model.training  # restored
    n = 500
    out = model.predict(batch["verts_xyz"], batch["verts_transform"], n_points=n)
    assert out.points.shape == out.normals.shape == (2, n, 3) and out.branch.shape == (2, n)
    for b in range(2):
        idx = ops.farthest_point_sample(full.points[b : b + 1], n)[0]
        assert torch.equal(out.points[b], full.points[b, idx])
        assert torch.equal(out.branch[b], full.branch[idx])
    with pytest.raises(ValueError, match="n_points"):
        model.predict(batch["verts_xyz"], batch["verts_transform"], n_points=10**7)


def test_parameter_counts_agree_with_the_config(synthetic_shards: Path) -> None:
    """The built model's counts, the config-only counts (`model.net.counts.parameter_counts`, no subject) and an
    independent count (the numel of every parameter, grouped by its name's first part) agree, key for key."""
    consts = SubjectConstants.load(synthetic_shards)
    for deform_only in (False, True):
        model = _model(synthetic_shards, deform_only=deform_only)
        counts = model.parameter_counts()
        assert counts == parameter_counts(ModelConfig.tiny(), n_vertices=consts.n_vertices, deform_only=deform_only)
        by_name: dict[str, int] = {}
        for name, p in model.named_parameters():
            top = name.split(".")[0]
            by_name[top] = by_name.get(top, 0) + p.numel()
            if name.startswith(("part_encoder.part_net.", "part_encoder.global_net.")):
                key = "part_pointnet2" if ".part_net." in name else "global_pointnet"
                by_name[key] = by_name.get(key, 0) + p.numel()
        codes = by_name.pop("local_codes") + by_name.pop("global_code")
        assert codes == counts["garment_codes"] == (consts.n_vertices + 1) * model.config.code_dim
        assert {k: v for k, v in counts.items() if v and k not in ("networks", "garment_codes", "total")} == by_name
        assert counts["networks"] == sum(
            by_name[k] for k in ("local_encoder", "decoder", "part_encoder", "generator") if k in by_name
        )
        assert counts["total"] == sum(p.numel() for p in model.parameters())
        groups = model.module_groups()
        assert sum(p.numel() for g in groups.values() for p in g) == counts["total"]


def test_forward_is_gathers_and_mlps_only(synthetic_shards: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The grouping (FPS, ball query, kNN/three-NN) is computed once at construction, never in forward — with or
    without flips."""
    model = _model(synthetic_shards)
    batch = _batch(synthetic_shards, [0, 1])
    ref = model(batch["verts_xyz"], batch["verts_transform"], torch.tensor([True, False]))

    def boom(*args: object, **kwargs: object) -> None:
        raise AssertionError("grouping recomputed in forward")

    for name in ("farthest_point_sample", "ball_query", "knn", "three_nn"):
        monkeypatch.setattr(ops, name, boom)
    out = model(batch["verts_xyz"], batch["verts_transform"], torch.tensor([True, False]))
    assert torch.equal(out.points, ref.points)


def test_no_generated_region_builds_no_generator(synthetic_shards: Path) -> None:
    consts = SubjectConstants.load(synthetic_shards)
    tight = dataclasses.replace(consts, cutmap=torch.where(consts.cutmap == GENERATED, DEFORMED, consts.cutmap))
    model = FreeCloth(ModelConfig.tiny(), tight).eval()
    assert model.generator is None and model.n_generated == 0
    assert model.n_output_points == consts.n_points
    # too few condition points for the part encoder's first grouping level: a clear error
    assert consts.leg_pool_face is not None and consts.leg_pool_bary is not None
    few = dataclasses.replace(
        consts, leg_pool_face=consts.leg_pool_face[..., :8], leg_pool_bary=consts.leg_pool_bary[..., :8, :]
    )
    with pytest.raises(ArtifactError, match=r"condition sets \(pool\): 8 points per part.*leg_samples"):
        FreeCloth(ModelConfig.tiny(), few)
    legacy = dataclasses.replace(consts, leg_ids=consts.leg_ids[:, :8])
    with pytest.raises(ArtifactError, match=r"condition sets \(uv\): 8 points per part"):
        FreeCloth(ModelConfig.tiny().replace(condition_sampling="uv"), legacy)


def test_subject_constants_errors_name_the_field(synthetic_shards: Path) -> None:
    arrays = dict(np.load(synthetic_shards / "subject.npz"))
    del arrays["leg_ids"]
    with pytest.raises(ArtifactError, match="missing array 'leg_ids'"):
        SubjectConstants.from_arrays(arrays, "x.npz")
    arrays = dict(np.load(synthetic_shards / "subject.npz"))
    arrays["cutmap"] = arrays["cutmap"][:-1]
    with pytest.raises(ArtifactError, match="cutmap"):
        SubjectConstants.from_arrays(arrays, "x.npz")


# ------------------------------------------------------------------------------ official options and the pool


def _official_tiny() -> ModelConfig:
    """tiny sizes with the official options."""
    return ModelConfig.tiny().replace(
        flip="posed-x", condition_normals="face", body_normals="face", unclothed_normals="predicted"
    )


def test_official_flip_negates_x_of_the_posed_condition_only(synthetic_shards: Path) -> None:
    g = torch.Generator().manual_seed(0)
    cond = torch.randn(3, 4, 10, 9, generator=g)
    flip = torch.tensor([True, False, True])
    once = flip_condition(cond, flip, "posed-x")
    assert torch.equal(flip_condition(once, flip, "posed-x"), cond)
    expect = cond[0].clone()
    expect[..., [3, 6]] *= -1  # x of posed xyz and posed normal; canonical xyz and the part order stay
    assert torch.equal(once[0], expect) and torch.equal(once[1], cond[1])
    torch.manual_seed(0)
    model = FreeCloth(_official_tiny(), SubjectConstants.load(synthetic_shards)).eval()
    batch = _batch(synthetic_shards, [0, 1, 2])
    c = model.condition(batch["verts_xyz"])
    xyz, nrm = model.generate(c, flip)
    # from scratch: negate x of the posed channels, group the (unchanged) canonical points anew, negate x back
    enc, gen = model.part_encoder, model.generator
    assert enc is not None and gen is not None
    ref_xyz, ref_nrm = gen(enc(flip_condition(c, None, "posed-x"), recompute_topology=True))
    sign = torch.tensor([-1.0, 1.0, 1.0])
    for b in (0, 2):
        torch.testing.assert_close(xyz[b], ref_xyz[b] * sign, atol=2e-5, rtol=0)
        torch.testing.assert_close(nrm[b], ref_nrm[b] * sign, atol=2e-5, rtol=0)
    torch.testing.assert_close(xyz[1], model.generate(c)[0][1], atol=2e-5, rtol=0)


def test_official_normals_are_face_normals_and_predicted_on_unclothed_points(synthetic_shards: Path) -> None:
    consts = SubjectConstants.load(synthetic_shards)
    torch.manual_seed(0)
    model = FreeCloth(_official_tiny(), consts).eval()
    v, f = consts.canonical_vertices.double().numpy(), consts.faces.numpy()
    # body-point normals: the canonical triangle's normal, as the pipeline's body.normals = face computes them
    ref = point_normals(v, f, _bp_of(consts), kind="face")
    order = torch.cat([model.idx_unclothed, model.idx_deformed]).numpy()
    np.testing.assert_allclose(model.body_normal.numpy(), ref[order], atol=1e-6)
    batch = _batch(synthetic_shards, [0, 3])
    # condition normals: the posed triangle's (numpy, float64)
    cond = model.condition(batch["verts_xyz"]).double().numpy()
    verts = batch["verts_xyz"][1].double().numpy()
    tri = verts[model.leg_corners[0].numpy()]  # set 0's triangles: (P, L, 3 corners, 3)
    n = np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
    np.testing.assert_allclose(cond[1, ..., 6:9], n / np.linalg.norm(n, axis=-1, keepdims=True), atol=1e-5)
    # unclothed points: still the posed body points, no residual, but the decoder's normals
    out = model(batch["verts_xyz"], batch["verts_transform"])
    ours = FreeCloth(ModelConfig.tiny().replace(body_normals="face"), consts).eval()
    ref_out = ours(batch["verts_xyz"], batch["verts_transform"])
    assert torch.equal(out.branch_points(UNCLOTHED), ref_out.branch_points(UNCLOTHED))
    nu = model.n_unclothed
    assert not torch.allclose(out.normals[:, :nu], ref_out.normals[:, :nu], atol=1e-2)
    assert torch.count_nonzero(out.residuals[:, consts.cutmap == UNCLOTHED]) == 0
    assert torch.count_nonzero(out.displacement[:, :nu]) == 0


def _bp_of(consts: SubjectConstants):  # type: ignore[no-untyped-def]
    from pipeline.body.points import BodyPoints

    n = consts.n_points
    return BodyPoints(consts.bp_face.numpy(), consts.bp_bary.numpy(), np.zeros((n, 2), np.int32), 48)


def test_displacement_is_the_posed_offset_from_the_body(synthetic_shards: Path) -> None:
    consts = SubjectConstants.load(synthetic_shards)
    model = _model(synthetic_shards)
    ds = FrameDataset(synthetic_shards, "train")
    items = [ds[i] for i in (0, 5)]
    batch = collate(items)
    out = model(batch["verts_xyz"], batch["verts_transform"])
    idx = torch.nonzero(consts.cutmap == DEFORMED).flatten().numpy()
    nu = model.n_unclothed
    for b, item in enumerate(items):  # x_d − p_i (the posed body point of the shards) = R_i r_c
        ref = out.branch_points(DEFORMED)[b].double().numpy() - item["body_xyz"][idx].astype(np.float64)
        np.testing.assert_allclose(out.displacement[b, nu:].double().numpy(), ref, atol=3e-6)


def test_condition_sets_vary_per_item_without_regrouping(synthetic_shards: Path) -> None:
    consts = SubjectConstants.load(synthetic_shards)
    model = _model(synthetic_shards)
    assert consts.leg_pool_face is not None and model.n_condition_sets == consts.leg_pool_face.shape[0] == 4
    batch = _batch(synthetic_shards, [0, 1, 2])
    sets = torch.tensor([0, 3, 1])
    flip = torch.tensor([False, True, True])
    out = model(batch["verts_xyz"], batch["verts_transform"], flip, sets)
    for b in range(3):  # a mixed batch equals its items one by one
        one = model(
            batch["verts_xyz"][b : b + 1], batch["verts_transform"][b : b + 1], flip[b : b + 1], sets[b : b + 1]
        )
        torch.testing.assert_close(one.generated[0], out.generated[b], atol=2e-5, rtol=0)
    # another set is other points: another condition and another garment; set 0 is what predict uses
    other = model(batch["verts_xyz"], batch["verts_transform"], None, torch.tensor([2, 2, 2]))
    assert not torch.allclose(other.generated, model(batch["verts_xyz"], batch["verts_transform"]).generated, atol=1e-4)
    c0, c2 = model.condition(batch["verts_xyz"]), model.condition(batch["verts_xyz"], torch.tensor([2, 2, 2]))
    assert not torch.allclose(c0[..., :3], c2[..., :3])
    # each set's grouping is the one of its own canonical points
    enc = model.part_encoder
    assert enc is not None
    ref, _ = model.generator(enc(c2, recompute_topology=True))  # type: ignore[misc]
    torch.testing.assert_close(other.generated, ref, atol=2e-5, rtol=0)
    with pytest.raises(ValueError, match="cond_set"):
        model(batch["verts_xyz"], batch["verts_transform"], None, torch.tensor([0, 1, 4]))
    # "first" and "uv" build one set only
    for sampling in ("first", "uv"):
        m = FreeCloth(ModelConfig.tiny().replace(condition_sampling=sampling), consts)
        assert m.n_condition_sets == 1


def test_the_pool_is_distinct_and_area_uniform_unlike_the_legacy_uv_set(body_model) -> None:  # type: ignore[no-untyped-def]
    from pipeline.body.geometry import face_areas

    v, f, vp = (np.asarray(a) for a in (body_model.canonical_vertices, body_model.faces, body_model.vertex_parts))
    bp = rasterize_uv(body_model.corner_uvs, 256)
    legacy = leg_condition_ids(point_parts(vp, f, bp.face, bp.bary), 2048, seed=0)
    face, bary = leg_condition_pool(v, f, vp, 2048, 4, seed=0)
    assert face.shape == (4, 4, 2048) and bary.shape == (4, 4, 2048, 3)
    np.testing.assert_allclose(bary.sum(-1), 1.0, atol=1e-6)
    area = face_areas(v, f)

    def chi2(faces: np.ndarray, part: Part) -> float:
        """χ² (9 dof) of the points on the part's interior triangles over 10 equal-area bins of them."""
        inner = np.flatnonzero((vp[f] == int(part)).all(1))
        cum = np.cumsum(area[inner]) / area[inner].sum()
        edges = inner[np.searchsorted(cum, np.linspace(0, 1, 11)[1:-1])]
        counts = np.bincount(np.searchsorted(edges, faces[np.isin(faces, inner)], side="right"), minlength=10)
        return float(((counts - counts.mean()) ** 2 / counts.mean()).sum())

    pool_chi2, legacy_chi2 = [], []
    for j, part in enumerate(LEG_PARTS):
        for k in range(4):
            key = np.concatenate([face[k, j, :, None], bary[k, j]], axis=1)
            assert len(np.unique(key, axis=0)) == 2048  # distinct points
            assert (point_parts(vp, f, face[k, j], bary[k, j]) == int(part)).all()  # on the part
            pool_chi2.append(chi2(face[k, j], part))
        legacy_chi2.append(chi2(bp.face[legacy[j]], part))
    assert float(np.mean(pool_chi2)) < 18  # χ²(9) has mean 9 for an area-uniform draw
    assert min(legacy_chi2) > 40  # the UV layout's density is not area-uniform
    assert min(len(np.unique(r)) for r in legacy) < 0.6 * 2048  # and drawn with replacement


def test_loss_forms_on_a_model_output(synthetic_shards: Path) -> None:
    from model.train.config import LossConfig
    from model.train.losses import compute_losses

    consts = SubjectConstants.load(synthetic_shards)
    model = _model(synthetic_shards)
    ds = FrameDataset(synthetic_shards, "train")
    items = [ds[i] for i in (1, 4)]
    batch = collate(items)
    out = model(batch["verts_xyz"], batch["verts_transform"])
    official = compute_losses(model, out, batch["scan_xyz"], batch["scan_normal"], LossConfig())
    paper = compute_losses(model, out, batch["scan_xyz"], batch["scan_normal"], LossConfig.paper())
    idx = torch.nonzero(consts.cutmap == DEFORMED).flatten().numpy()
    nu, nd = model.n_unclothed, len(idx)
    sq_posed, sq_canon = 0.0, 0.0
    for b, item in enumerate(items):  # independent: x_d − p_i from the shards' posed points and transforms
        d = out.branch_points(DEFORMED)[b].double().numpy() - item["body_xyz"][idx].astype(np.float64)
        r_c = np.linalg.solve(item["body_transform"][idx, :3, :3].astype(np.float64), d[..., None])[..., 0]
        sq_posed += float((d**2).sum())
        sq_canon += float((r_c**2).sum())
    # official: mean over B · (N_u + N_d) · 3 posed components (zeros on unclothed); paper: mean_d ‖r_c‖²
    assert float(official["residual"]) == pytest.approx(sq_posed / (2 * (nu + nd) * 3), rel=1e-4)
    assert float(paper["residual"]) == pytest.approx(sq_canon / (2 * nd), rel=1e-4)
    # codes: official mean squares of the vertex codes; paper ‖·‖² of the codes interpolated at the deformed points
    z = model.local_codes.detach().double().numpy()
    corners = consts.faces.numpy()[consts.bp_face.numpy()[idx]]
    z_i = (z[corners] * consts.bp_bary.numpy()[idx][..., None]).sum(1)
    h = model.global_code.detach().double().numpy()
    assert float(paper["code"]) == pytest.approx(float((z_i**2).sum(1).mean() + (h**2).sum()), rel=1e-5)
    assert float(official["code"]) == pytest.approx(float((z**2).mean() + (h**2).mean()), rel=1e-5)
    # Chamfer / normal forms: the same matches, point vs plane m2s, ‖·‖₁ vs its mean
    assert float(paper["s2m"]) == pytest.approx(float(official["s2m"]), rel=1e-6)
    assert float(paper["m2s"]) > float(official["m2s"])


def _anchored(root: Path, seed: int = 0) -> FreeCloth:
    cfg = ModelConfig.tiny()
    cfg = cfg.replace(generator=dataclasses.replace(cfg.generator, anchor="body"))
    torch.manual_seed(seed)
    return FreeCloth(cfg, SubjectConstants.load(root))


def test_body_anchored_generator_starts_on_the_loose_body_points_and_learns_away(synthetic_shards: Path) -> None:
    from scipy.spatial import cKDTree

    model = _anchored(synthetic_shards)
    consts = SubjectConstants.load(synthetic_shards)
    loose = consts.bp_canonical[consts.cutmap == GENERATED].double().numpy()
    gen = model.generator
    assert gen is not None
    n = gen.n_points
    anchors = gen.anchor_xyz.double().numpy()
    # every anchor is one of the generated region's canonical body points; distinct while there are enough of them
    assert float(cKDTree(loose).query(anchors)[0].max()) == 0.0
    assert len(np.unique(anchors, axis=0)) == min(n, len(loose))
    # untrained, in eval and training mode, the generated points are the anchors and their normals the body's
    batch = _batch(synthetic_shards, [0, 1])
    out = model.eval()(batch["verts_xyz"], batch["verts_transform"])
    assert torch.equal(out.generated, gen.anchor_xyz.expand(2, -1, -1))
    normals = out.normals[:, -n:]
    assert torch.allclose(normals, torch.nn.functional.normalize(gen.anchor_normal, dim=-1).expand(2, -1, -1))
    # one optimiser step on a Chamfer-like target moves them, and the step after reaches the inner layers too
    model.train()
    opt = torch.optim.Adam(gen.parameters(), lr=1e-2)
    target = torch.from_numpy(loose).float().mean(0)
    inner = gen.linears[0].weight.detach().clone()
    with torch.enable_grad():
        for _ in range(2):
            opt.zero_grad()
            model(batch["verts_xyz"], batch["verts_transform"]).generated.sub(target).square().sum().backward()
            opt.step()
    moved = model.eval()(batch["verts_xyz"], batch["verts_transform"]).generated
    assert float((moved - gen.anchor_xyz).abs().max()) > 1e-4
    assert not torch.equal(gen.linears[0].weight, inner)


def test_body_anchors_are_deterministic_and_rebuilt_for_a_checkpoint(synthetic_shards: Path) -> None:
    a, b = _anchored(synthetic_shards, seed=0), _anchored(synthetic_shards, seed=1)
    assert a.generator is not None and b.generator is not None
    assert torch.equal(a.generator.anchor_xyz, b.generator.anchor_xyz)  # from the subject, not the seed
    # not in the state dict: a checkpoint loads into a freshly built model, which has the same anchors
    assert not any("anchor" in k for k in a.state_dict())
    b.load_state_dict(a.state_dict())
    batch = _batch(synthetic_shards, [0])
    assert torch.equal(
        a.eval()(batch["verts_xyz"], batch["verts_transform"]).points,
        b.eval()(batch["verts_xyz"], batch["verts_transform"]).points,
    )


def test_generator_anchor_is_validated() -> None:
    from pipeline.errors import FreeclothError

    cfg = ModelConfig.tiny()
    with pytest.raises(FreeclothError, match=r"generator\.anchor: 'skin' is not one of box, body"):
        cfg.replace(generator=dataclasses.replace(cfg.generator, anchor="skin"))


def test_body_anchors_give_each_part_its_own_points_in_primitive_order() -> None:
    from model.net.generator import body_anchors

    # four well-separated parts, 40 candidate points around each; 8 primitives of 20 points (two per part)
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    parts = centres[:, None] + 0.05 * torch.randn(4, 30, 3, generator=g)
    cand = (centres[:, None] + 0.05 * torch.randn(4, 40, 3, generator=g)).reshape(-1, 3)[
        torch.randperm(160, generator=g)
    ]
    normal = torch.nn.functional.normalize(torch.randn(160, 3, generator=g), dim=-1)
    xyz, nrm = body_anchors(cand, normal, parts, n_primitives=8, per_primitive=20)
    assert xyz.shape == nrm.shape == (160, 3)
    part_of_row = (torch.cdist(xyz, centres).argmin(1)).reshape(8, 20)
    assert torch.equal(part_of_row, torch.arange(8)[:, None].expand(8, 20) // 2)  # primitive k ← part k // 2
    row_of = {tuple(p.tolist()): i for i, p in enumerate(cand)}
    assert torch.equal(nrm, normal[[row_of[tuple(p.tolist())] for p in xyz]])  # each anchor keeps its own normal
    # fewer anchors than candidates: a farthest-point subset, no repeats, still 8 × 10 rows
    few, _ = body_anchors(cand, normal, parts, n_primitives=8, per_primitive=10)
    assert len({tuple(p.tolist()) for p in few}) == 80
    assert bool(torch.isin(few, cand).all())
    # more anchors than candidates: all are used, each twice; a part short of points lends to the nearest others
    xyz2, _ = body_anchors(cand[:120], normal[:120], parts, n_primitives=8, per_primitive=30)
    counts = torch.unique(xyz2, dim=0, return_counts=True)[1]
    assert counts.numel() == 120 and bool((counts == 2).all())
