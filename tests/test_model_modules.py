"""Encoders, decoder, generator and configs of the FreeCloth model."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import nn

from model.net import ops
from model.net.config import ModelConfig, model_config
from model.net.counts import count_parameters, parameter_counts
from model.net.decoder import PoseDecoder
from model.net.encoders import PartPoseEncoder, PointNet2LocalEncoder, compute_topology
from model.net.generator import FoldingGenerator, make_grid
from model.train.losses import chamfer_loss
from pipeline.errors import FreeclothError


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _body(n: int, seed: int = 0) -> torch.Tensor:
    """A body-sized random point cloud (V, 3) in metres."""
    return torch.rand(n, 3, generator=_gen(seed)) * torch.tensor([0.5, 0.3, 1.6]) - torch.tensor([0.25, 0.15, 0.8])


def _cond(b: int, parts: int, n: int, seed: int = 1) -> torch.Tensor:
    """Condition points (B, P, n, 9): canonical xyz (fixed over the batch), posed xyz, unit posed normals."""
    g = _gen(seed)
    canonical = (torch.rand(1, parts, n, 3, generator=g) * 0.3).expand(b, -1, -1, -1)
    posed = canonical + 0.02 * torch.randn(b, parts, n, 3, generator=g)
    normal = nn.functional.normalize(torch.randn(b, parts, n, 3, generator=g), dim=-1)
    return torch.cat([canonical, posed, normal], dim=-1)


def _forbid_grouping(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: object, **kwargs: object) -> None:
        raise AssertionError("grouping recomputed in forward")

    for name in ("farthest_point_sample", "ball_query", "knn", "three_nn"):
        monkeypatch.setattr(ops, name, boom)


# ---------------------------------------------------------------- config


def test_paper_parameter_counts_match_the_paper() -> None:
    cfg = ModelConfig.official()  # the released sizes: the paper table's count
    counts = parameter_counts(cfg)
    print("\nparameter counts (paper):", counts)
    print("parameter counts (tiny):", parameter_counts(ModelConfig.tiny()))
    # paper Tab. (efficiency): 10.83 M parameters
    assert abs(counts["networks"] - 10.83e6) < 0.005e6
    assert counts["part_encoder"] == counts["part_pointnet2"] + counts["global_pointnet"]
    # POP decoder, derived from its structure: 4 shared layers, skip layer, two 3-layer heads, 9 BatchNorms
    h, d = cfg.decoder.hidden, cfg.decoder.in_dim
    assert d == 262
    expected = (d * h + h) + 3 * (h * h + h) + ((h + d) * h + h) + 2 * (2 * (h * h + h) + 3 * h + 3) + 9 * 2 * h
    assert counts["decoder"] == expected
    assert counts["garment_codes"] == 10475 * 64 + 64
    assert counts["total"] == counts["networks"] + counts["garment_codes"]
    tiny = parameter_counts(ModelConfig.tiny())
    assert tiny["networks"] < counts["networks"] / 50


def test_config_round_trip_and_errors() -> None:
    for name in ("official", "paper", "ours", "tiny"):
        cfg = model_config(name)
        assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(FreeclothError, match="unknown preset 'huge'"):
        model_config("huge")
    with pytest.raises(FreeclothError, match=r"decoder\.pose_dim"):
        ModelConfig.paper().replace(decoder=dataclasses.replace(ModelConfig.paper().decoder, pose_dim=64))
    with pytest.raises(FreeclothError, match=r"generator\.n_primitives"):
        cfg = ModelConfig.paper()
        cfg.replace(generator=dataclasses.replace(cfg.generator, n_primitives=6))
    with pytest.raises(FreeclothError, match="unknown key"):
        ModelConfig.from_dict({**ModelConfig.tiny().to_dict(), "extra": 1})


def test_paper_modules_forward_on_small_inputs() -> None:
    cfg = ModelConfig.official()
    torch.manual_seed(0)
    b, v = 2, 2100  # the first SA level needs ≥ 2048 points
    enc = PointNet2LocalEncoder(cfg.local_encoder)
    canonical = _body(v)
    enc.build_topology(canonical)
    posed = canonical + 0.01 * torch.randn(b, v, 3)
    code = enc(posed)
    assert code.shape == (b, v, 128) and bool(torch.isfinite(code).all())
    dec = PoseDecoder(cfg.decoder)
    residual, normal = dec(code, canonical[None], torch.randn(1, v, 3), torch.randn(b, v, 64), torch.randn(b, 64))
    assert residual.shape == normal.shape == (b, v, 3)
    part = PartPoseEncoder(cfg.part_encoder)
    cond = _cond(b, 4, 520)
    part.build_topology(cond[0, ..., :3])
    styles = part(cond)
    assert styles.shape == (b, 4, 512)
    gen = FoldingGenerator(dataclasses.replace(cfg.generator, grid=(4, 6)))  # widths as in the paper, small grid
    xyz, nml = gen(styles)
    assert xyz.shape == nml.shape == (b, 8 * 24, 3)
    assert FoldingGenerator(cfg.generator).n_points == 16384


# ---------------------------------------------------------------- local encoder


def test_local_encoder_topology_is_precomputed(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = ModelConfig.tiny().local_encoder
    enc = PointNet2LocalEncoder(cfg).eval()
    canonical = _body(300)
    enc.build_topology(canonical)
    topo = enc.topology.get()
    # level 1: FPS centres (start 0), ball query on canonical xyz, relative xyz, three-NN back to the vertices
    fps = ops.farthest_point_sample(canonical[None], cfg.sa[0].npoint)
    assert torch.equal(topo.centre_idx[0], fps)
    centres = canonical[fps[0]][None]
    assert torch.equal(topo.group_idx[0], ops.ball_query(centres, canonical[None], cfg.sa[0].radius, cfg.sa[0].nsample))
    assert torch.allclose(topo.rel_xyz[0], ops.relative_xyz(canonical[None], fps, topo.group_idx[0]))
    assert bool((topo.rel_xyz[0].norm(dim=-1) < cfg.sa[0].radius).all())
    assert topo.interp_idx[0].shape == (1, 300, 3)
    assert torch.allclose(topo.interp_weight[1].sum(-1), torch.ones(1, cfg.sa[0].npoint))
    # deeper centres index the level above; cumulative indices point at the same canonical vertices
    lvl1 = centres
    assert torch.equal(lvl1[0, topo.centre_idx[1][0]], canonical[topo.cumulative_idx[1][0]])

    posed = canonical + 0.02 * torch.randn(3, 300, 3, generator=_gen(3))
    with torch.no_grad():
        on_the_fly = enc(posed, canonical_xyz=canonical)
        _forbid_grouping(monkeypatch)
        stored = enc(posed)
    assert stored.shape == (3, 300, cfg.out_dim)
    assert torch.allclose(stored, on_the_fly, atol=1e-6)


def test_local_encoder_state_dict_restores_topology() -> None:
    cfg = ModelConfig.tiny().local_encoder
    enc = PointNet2LocalEncoder(cfg).eval()
    canonical = _body(200, seed=4)
    enc.build_topology(canonical)
    fresh = PointNet2LocalEncoder(cfg).eval()
    with pytest.raises(RuntimeError, match="build_topology"):
        fresh(canonical[None])
    fresh.load_state_dict(enc.state_dict())
    posed = canonical[None] + 0.01
    with torch.no_grad():
        assert torch.equal(fresh(posed), enc(posed))
    assert torch.equal(fresh.topology.group_idx_1, enc.topology.group_idx_1)


def test_local_encoder_codes_follow_the_pose_and_train() -> None:
    cfg = ModelConfig.tiny().local_encoder
    enc = PointNet2LocalEncoder(cfg)
    canonical = _body(250, seed=5)
    enc.build_topology(canonical)
    enc.eval()
    with torch.no_grad():
        a = enc(canonical[None].expand(2, -1, -1).clone())
        moved = canonical[None].repeat(2, 1, 1)
        moved[1] += torch.tensor([0.0, 0.0, 0.3])
        b = enc(moved)
        # batch elements are independent in eval mode, and the code depends on the posed coordinates
        assert torch.allclose(b[0], a[0], atol=1e-6)
        assert (b[1] - a[1]).abs().max() > 1e-3
        assert torch.allclose(enc(moved[1:2])[0], b[1], atol=1e-6)
    enc.train()
    out = enc(moved)
    out.square().mean().backward()
    first = enc.net.sa[0].mlp.net[0]
    assert first.in_features == 6 + 3  # cat(canonical, posed) + relative canonical xyz
    assert first.weight.grad is not None and first.weight.grad.abs().sum() > 0


# ---------------------------------------------------------------- part encoder


def test_part_encoder_stored_topology_and_part_locality(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = ModelConfig.tiny().part_encoder
    enc = PartPoseEncoder(cfg).eval()
    cond = _cond(2, 4, 64)
    with torch.no_grad():
        on_the_fly = enc(cond)
        enc.build_topology(cond[0, ..., :3])
        assert enc.topology.group_idx_0.shape == (4, cfg.sa[0].npoint, cfg.sa[0].nsample)
        _forbid_grouping(monkeypatch)
        stored = enc(cond)
        assert stored.shape == (2, 4, cfg.style_dim)
        assert torch.allclose(stored, on_the_fly, atol=1e-6)
        # part codes (first part_dim channels) are local to their part; the global code is shared by all parts
        moved = cond.clone()
        moved[:, 2, :, 3:6] += 0.1
        out = enc(moved)
        pd = cfg.part_dim
        for p in (0, 1, 3):
            assert torch.allclose(out[:, p, :pd], stored[:, p, :pd], atol=1e-6)
        assert (out[:, 2, :pd] - stored[:, 2, :pd]).abs().max() > 1e-4
        assert torch.allclose(out[:, 0, pd:], out[:, 3, pd:])
        assert (out[:, 0, pd:] - stored[:, 0, pd:]).abs().max() > 1e-4


def test_part_encoder_per_frame_grouping_uses_canonical_channels() -> None:
    enc = PartPoseEncoder(ModelConfig.tiny().part_encoder).eval()
    cond = _cond(1, 4, 48, seed=6)
    other = cond.clone()
    other[..., :3] = other[..., :3].flip(2)  # same points, other order: other FPS centres and groups
    with torch.no_grad():
        assert (enc(other) - enc(cond)).abs().max() > 1e-5
        enc.build_topology(cond[0, ..., :3])
        # with a stored topology the canonical channels are not read
        assert torch.equal(enc(other), enc(cond))
        assert not torch.equal(enc(other, recompute_topology=True), enc(cond))
    with pytest.raises(ValueError, match="cond"):
        enc(cond[..., :6])


def test_compute_topology_batches_subjects() -> None:
    specs = ModelConfig.tiny().local_encoder.sa
    xyz = torch.stack([_body(100, seed=7), _body(100, seed=8)])
    topo = compute_topology(xyz, specs)
    single = compute_topology(xyz[1:], specs)
    for field in ("centre_idx", "group_idx", "interp_idx"):
        for a, b in zip(getattr(topo, field), getattr(single, field), strict=True):
            assert torch.equal(a[1:], b)


# ---------------------------------------------------------------- decoder


def test_decoder_structure_and_pointwise() -> None:
    cfg = ModelConfig.tiny().decoder
    dec = PoseDecoder(cfg).eval()
    linears = [m for m in dec.modules() if isinstance(m, nn.Linear)]
    assert len(linears) == 4 + 1 + 3 + 3  # eight layers on each path (five shared)
    assert dec.skip.linear.in_features == cfg.hidden + cfg.in_dim
    assert all(isinstance(m, nn.Softplus) for m in (dec.shared[0].act, dec.residual_head[1].act))
    g = _gen(9)
    b, n = 2, 50
    inputs = (
        torch.randn(b, n, cfg.pose_dim, generator=g),
        torch.randn(b, n, 3, generator=g),
        torch.randn(b, n, 3, generator=g),
        torch.randn(b, n, cfg.code_dim, generator=g),
        torch.randn(b, cfg.code_dim, generator=g),
    )
    with torch.no_grad():
        res, nml = dec(*inputs)
        assert res.shape == nml.shape == (b, n, 3)
        # 1×1 convolutions: permuting the points permutes the outputs
        perm = torch.randperm(n, generator=g)
        res_p, nml_p = dec(*[x[:, perm] if x.dim() == 3 else x for x in inputs])
        assert torch.allclose(res_p, res[:, perm], atol=1e-6) and torch.allclose(nml_p, nml[:, perm], atol=1e-6)
        # the global code reaches every point
        res_g, _ = dec(*inputs[:4], inputs[4] + 1.0)
        assert (res_g - res).abs().min() > 0
    with pytest.raises(ValueError, match="channels"):
        dec(inputs[0][..., :-1], *inputs[1:])


# ---------------------------------------------------------------- generator


def test_generator_outputs_and_part_styles() -> None:
    cfg = dataclasses.replace(ModelConfig.tiny().generator, xyz_scale=0.5, xyz_centre=(0.1, -0.2, 0.3))
    gen = FoldingGenerator(cfg).eval()
    k, g_pts = cfg.n_primitives, cfg.points_per_primitive
    styles = torch.randn(3, 4, cfg.style_dim, generator=_gen(10))
    with torch.no_grad():
        xyz, nml = gen(styles)
        assert xyz.shape == nml.shape == (3, k * g_pts, 3) and gen.n_points == k * g_pts
        centre = torch.tensor(cfg.xyz_centre)
        assert bool(((xyz - centre).abs() < cfg.xyz_scale).all())
        assert torch.allclose(nml.norm(dim=-1), torch.ones(3, k * g_pts), atol=1e-5)
        # primitive k follows part k // 2: changing part 1's style moves primitives 2 and 3 only
        moved = styles.clone()
        moved[:, 1] += 1.0
        xyz2, _ = gen(moved)
        diff = (xyz2 - xyz).abs().amax(dim=-1).reshape(3, k, g_pts).amax(dim=(0, 2))
        assert diff[2] > 1e-4 and diff[3] > 1e-4
        assert float(diff[[0, 1, 4, 5, 6, 7]].max()) < 1e-6
        # an explicit centre shifts the points
        shift = torch.tensor([[1.0, 2.0, 3.0]]).expand(3, 3)
        xyz3, _ = gen(styles, centre=shift)
        assert torch.allclose(xyz3 - shift[:, None], xyz - centre, atol=1e-6)
    assert gen.primitive_part(4).tolist() == [0, 0, 1, 1, 2, 2, 3, 3]


def test_make_grid() -> None:
    grid = make_grid(32, 64)
    assert grid.shape == (2048, 2)
    assert torch.equal(grid[0], torch.tensor([-1.0, -1.0])) and torch.equal(grid[-1], torch.tensor([1.0, 1.0]))
    assert torch.allclose(grid[1] - grid[0], torch.tensor([0.0, 2 / 63]))


def test_tiny_model_trains_end_to_end() -> None:
    """A few Adam steps on tiny modules: encoders + generator fit a target cloud by Chamfer, decoder codes shrink."""
    torch.manual_seed(0)
    cfg = ModelConfig.tiny()
    enc = PointNet2LocalEncoder(cfg.local_encoder)
    canonical = _body(200, seed=11)
    enc.build_topology(canonical)
    dec = PoseDecoder(cfg.decoder)
    part = PartPoseEncoder(cfg.part_encoder)
    cond = _cond(2, 4, 40, seed=12)
    part.build_topology(cond[0, ..., :3])
    gen = FoldingGenerator(cfg.generator)
    target = torch.rand(2, 300, 3, generator=_gen(13)) * 0.2
    normals = nn.functional.normalize(torch.randn(2, 300, 3, generator=_gen(14)), dim=-1)
    posed = canonical[None] + 0.01 * torch.randn(2, 200, 3, generator=_gen(15))
    local_codes = nn.Parameter(torch.randn(1, 200, cfg.code_dim) * 0.01)
    global_code = nn.Parameter(torch.randn(1, cfg.code_dim) * 0.01)
    modules = nn.ModuleList([enc, dec, part, gen])
    opt = torch.optim.Adam([*modules.parameters(), local_codes, global_code], lr=3e-3)
    losses = []
    for _ in range(25):
        code = enc(posed)
        residual, _ = dec(code, canonical[None], canonical[None], local_codes.expand(2, -1, -1), global_code)
        xyz, _ = gen(part(cond))
        loss = chamfer_loss(xyz, target, normals) + residual.square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]
    assert count_parameters(modules) == parameter_counts(cfg)["networks"]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_modules_move_to_cuda_with_their_topology() -> None:
    cfg = ModelConfig.tiny()
    canonical = _body(200, seed=16)
    enc = PointNet2LocalEncoder(cfg.local_encoder).eval()
    enc.build_topology(canonical)
    part = PartPoseEncoder(cfg.part_encoder).eval()
    cond = _cond(2, 4, 40, seed=17)
    part.build_topology(cond[0, ..., :3])
    gen = FoldingGenerator(cfg.generator).eval()
    posed = canonical[None] + 0.01
    with torch.no_grad():
        code, styles = enc(posed), part(cond)
        xyz, _ = gen(styles)
        enc.cuda(), part.cuda(), gen.cuda()
        assert enc.topology.group_idx_0.is_cuda
        assert torch.allclose(enc(posed.cuda()).cpu(), code, atol=1e-5)
        styles_c = part(cond.cuda())
        assert torch.allclose(styles_c.cpu(), styles, atol=1e-5)
        assert torch.allclose(gen(styles_c)[0].cpu(), xyz, atol=1e-5)
