"""The `official`, `paper` and `ours` presets, item by item: `official` against the released FreeCloth code
(AlvinYH/FreeCloth config/config.yaml, lib/freecloth_model.py, lib/model/losses.py), `paper` against the paper's text
(supp. "Training", Sec. 3.4 equations, supp. architecture), `ours` = `official` except the named options; the generated
point count by garment; the preset table."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from test_freecloth_model import session_synthetic_shards

from model.net.config import ModelConfig
from model.net.counts import parameter_counts
from model.train.checkpoints import build_model, garment_of
from model.train.config import LossConfig, TrainConfig, generated_points_for
from model.train.presets import ITEMS, preset_markdown, preset_rows, preset_value
from pipeline.errors import FreeclothError

# The released code's values (config/config.yaml unless noted).
OFFICIAL_TRAIN = {
    "lr_deformer": 3e-4,  # model.optim.lr
    "lr_generator": 5e-4,  # model.optim.lr_gen
    "lr_codes": 5e-4,  # model.optim.lr_code
    "batch_size": 8,  # datamodule.params.batch_size
    "epochs": 1000,  # trainer.max_epochs
    "grad_clip": 0.1,  # trainer.gradient_clip_val
    "flip_prob": 0.5,  # torch.randint(2, (B,)) per item (lib/freecloth_model.py)
    "amp": False,  # Lightning's default 32-bit precision; no precision key in the config
    "generated_points": "garment",  # generator.num_points 16384, raised to 32768 for long dresses as the paper says
}
OFFICIAL_LOSS = {
    "chamfer": 1e4,  # lambda_cd
    "chamfer_m2s": "plane",  # compute_cd_nml: m2s projected on the closest GT normal (POP)
    "normal": 1.0,  # lambda_nml
    "normal_warmup": 1e-6,  # training_step: 1e-6 * nml before epoch_start_nml
    "normal_start_epoch": 400,  # epoch_start_nml
    "normal_reduction": "mean",  # normal_loss: F.l1_loss(reduction='none').mean(-1)
    "bidirectional_normal": True,  # use_normal_bidirectional
    "residual": 1e4,  # lambda_reg
    "residual_form": "official",  # torch.mean(residual ** 2) of the rotated, scaled residual of body_pc (u + d)
    "code": 1.0,  # lambda_latent_local = lambda_latent_global = 1.0
    "code_form": "official",  # torch.mean(code ** 2) each
    "collision": 0.025,  # lambda_collision
    "collision_form": "official",  # sdf[sdf > -thr] = 0; relu(-sdf).sum() / B
    "collision_threshold": 0.005,  # collision_threshold
}
OFFICIAL_MODEL = {
    "flip": "posed-x",  # gen_cond_pc[..., 3:6] and [..., 6:9] times (±1, 1, 1); gen_pc, gen_nml times flip
    "condition_normals": "face",  # sample_dual_points: posed face normals
    "body_normals": "face",  # sample_points_with_bary: canonical face normals (cano_nml)
    "unclothed_normals": "predicted",  # decoder on default + deformed, residual[default_mask] = 0
    "condition_sampling": "pool",  # re-sampled per item in the dataset (the pool is its fixed-topology form)
    "residual_scale": 0.01,  # residual_scaling
    "code_init_std": 0.01,  # normal_(mean=0., std=0.01)
    "code_dim": 64,  # dim_outfit_code
}

# The paper's text (supp. "Training", Sec. 3.4 equations, supp. architecture); silent items take the official value.
PAPER_TRAIN = {**OFFICIAL_TRAIN, "lr_generator": 3e-4, "lr_codes": 3e-4}  # "a learning rate of 3.0 × 10^-4"
PAPER_LOSS = {
    **OFFICIAL_LOSS,
    "chamfer_m2s": "point",  # Eq. L_cd: min_j ‖x_i − x̂_j‖² both ways
    "normal_warmup": 0.0,  # "we only activate the normal loss from the 400th epoch"
    "normal_reduction": "sum",  # Eq. L_n: ‖n_i − n̂‖₁
    "bidirectional_normal": False,  # Eq. L_n: predicted → GT only
    "residual": 2e3,  # λ_rd = 2 × 10^3
    "residual_form": "paper",  # L_rd = 1/N_d Σ ‖r_i^c‖²
    "code_form": "paper",  # L_rg = Σ 1/N_d ‖z_i^g‖² + ‖h^g‖²
    "collision": 0.02,  # λ_col = 2 × 10^-2
    "collision_form": "paper",  # L_c = 1/N_g Σ max(ε − d, 0); ε not stated: the official 5 mm
}
PAPER_MODEL = {**OFFICIAL_MODEL, "unclothed_normals": "body"}  # "we simply replicate unclothed regions"
OURS_OPTIONS = {"condition_normals", "body_normals", "unclothed_normals"}  # measured: benchmarks/options.yaml


def _check(cfg: TrainConfig, train: dict, loss: dict, model: dict) -> None:
    for key, value in train.items():
        assert getattr(cfg, key) == value, key
    for key, value in loss.items():
        assert getattr(cfg.loss, key) == value, f"loss.{key}"
    m = cfg.get_model_config()
    for key, value in model.items():
        assert getattr(m, key) == value, f"model.{key}"


def test_official_preset_is_the_released_config() -> None:
    cfg = TrainConfig.from_preset("official")
    _check(cfg, OFFICIAL_TRAIN, OFFICIAL_LOSS, OFFICIAL_MODEL)
    assert cfg == TrainConfig()  # the defaults are the official code
    m = cfg.get_model_config()
    assert m.local_encoder.out_dim == 128 and m.decoder.in_dim == 128 + 3 + 3 + 64 + 64  # dim_pose_code 128
    assert m.generator.n_primitives == 8 and m.part_encoder.n_parts == 4  # n_primitives; the 4 leg parts
    assert m.generator.anchor == "box"  # sparenet: absolute coordinates, no template (issue 21 §3's "body" is ours)
    assert parameter_counts(m)["networks"] == 10_826_644  # the paper's 10.83 M (efficiency table)


def test_paper_preset_is_the_papers_text() -> None:
    cfg = TrainConfig.from_preset("paper")
    _check(cfg, PAPER_TRAIN, PAPER_LOSS, PAPER_MODEL)
    m = cfg.get_model_config()
    assert m.local_encoder.out_dim == 256 and m.decoder.pose_dim == 256  # "M_p = 256"
    assert m.generator.n_primitives == 8  # "K surface elements (8 in our experiments)"
    assert LossConfig.paper() == cfg.loss


def test_ours_is_official_but_for_the_named_options() -> None:
    ours, official = TrainConfig.from_preset("ours"), TrainConfig.from_preset("official")
    assert ours.model_dump(exclude={"preset"}) == official.model_dump(exclude={"preset"})
    mo, mf = ours.get_model_config(), official.get_model_config()
    differ = {k for k in OFFICIAL_MODEL if getattr(mo, k) != getattr(mf, k)}
    assert differ == OURS_OPTIONS
    assert (mo.flip, mo.condition_normals, mo.body_normals, mo.unclothed_normals) == (
        "posed-x",
        "vertex",
        "artifact",
        "body",
    )
    assert mo.replace(name="official", **{k: getattr(mf, k) for k in OURS_OPTIONS}) == mf
    # tiny keeps the pre-issue-11 options (the baseline of benchmarks/options.yaml): mirror-swap flips
    tiny = ModelConfig.tiny()
    assert tiny.flip == "mirror-swap" and all(getattr(tiny, k) == getattr(mo, k) for k in OURS_OPTIONS)


def test_generated_points_by_garment() -> None:
    assert generated_points_for("garment", "longdress") == 32768
    for garment in ("skirt", "dress", None):
        assert generated_points_for("garment", garment) == 16384
    assert generated_points_for(8192, "longdress") == 8192 and generated_points_for(None, "longdress") is None
    for preset in ("official", "paper", "ours"):
        cfg = TrainConfig.from_preset(preset)
        assert cfg.get_model_config("longdress").generator.grid == (64, 64)  # 8 × 64 × 64 = 32,768
        assert cfg.get_model_config("skirt").generator.grid == (32, 64)  # 8 × 32 × 64 = 16,384
    tiny = TrainConfig.from_preset("tiny")
    assert tiny.get_model_config("longdress").generator.n_points == ModelConfig.tiny().generator.n_points
    # an explicit grid override wins over the garment rule
    over = TrainConfig.from_preset("official").with_overrides({"model": {"generator": {"grid": [16, 64]}}})
    assert over.get_model_config("longdress").generator.n_points == 8 * 16 * 64
    with pytest.raises(FreeclothError, match="generated points 1000"):
        TrainConfig.from_preset("official").with_overrides({"generated_points": 1000})


def test_the_model_is_sized_by_the_shards_garment(
    tmp_path: Path, tmp_path_factory: pytest.TempPathFactory, body_model: object
) -> None:
    src = session_synthetic_shards(tmp_path_factory, body_model)
    shards = tmp_path / "shards"
    shards.mkdir()
    shutil.copy(src / "subject.npz", shards / "subject.npz")
    meta = json.loads((src / "subject.json").read_text())
    cfg = TrainConfig.from_preset("tiny").with_overrides({"generated_points": "garment"})
    for garment, n in (("longdress", 32768), ("skirt", 16384), (None, 16384)):
        (shards / "subject.json").write_text(json.dumps({**meta, "garment": garment}))
        assert garment_of(shards) == garment
        assert build_model(cfg, shards).n_generated == n


def test_demo_shards_record_the_garment(demo_pipeline: dict) -> None:
    shards = Path(demo_pipeline["results"]["shards"].artifact.path)
    assert garment_of(shards) == demo_pipeline["subject"].garment_type()


def test_preset_table_reads_the_presets() -> None:
    rows = preset_rows()
    assert [r["item"] for r in rows] == [it.name for it in ITEMS]
    by = {r["item"]: r for r in rows}
    assert by["λ_rd"]["paper"] == 2e3 and by["λ_rd"]["official"] == 1e4
    assert by["flip"]["ours"] == "posed-x" and by["N_g, long dress"]["official"] == 32768
    text = preset_markdown()
    assert "| λ_col | **0.02** | 0.025 | 0.025 |" in text  # differences from official in bold
    assert "| unclothed normals | **body** | predicted | **body** |" in text
    for it in ITEMS:
        assert preset_value(it, "official") == by[it.name]["official"]
