"""The presets side by side: every item where `paper`, `official` and `ours` can differ, with where each value comes
from. `preset_rows()` reads the values from the presets themselves (`TrainConfig.from_preset` and its `ModelConfig`),
so the table cannot drift from the code; tests/test_presets.py pins each value against the paper and the released
code. Print it with ``.venv/bin/python -m model.train.presets`` (Markdown).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from model.net.config import ModelConfig
from model.train.config import TrainConfig, generated_points_for

__all__ = ["COMPARED", "ITEMS", "Item", "preset_markdown", "preset_rows", "preset_value"]

COMPARED = ("paper", "official", "ours")


@dataclass(frozen=True)
class Item:
    """One row: a name, how to read it from a (TrainConfig, ModelConfig) pair, where the paper and the released code
    state it ("silent" when the paper does not; the preset then takes the official value)."""

    name: str
    get: Callable[[TrainConfig, ModelConfig], Any]
    paper_source: str
    official_source: str


def _n_gen(cfg: TrainConfig, garment: str) -> Any:
    return generated_points_for(cfg.generated_points, garment)


ITEMS: tuple[Item, ...] = (
    Item("optimizer lr: deformer", lambda c, m: c.lr_deformer, "supp. Training: 3e-4", "config.yaml optim.lr"),
    Item("optimizer lr: generator", lambda c, m: c.lr_generator, "one lr stated (3e-4)", "optim.lr_gen"),
    Item("optimizer lr: garment codes", lambda c, m: c.lr_codes, "one lr stated (3e-4)", "optim.lr_code"),
    Item("batch size", lambda c, m: c.batch_size, "supp. Training: 8", "datamodule.params.batch_size"),
    Item("epochs", lambda c, m: c.epochs, "supp. Training: 1000", "trainer.max_epochs"),
    Item("gradient-norm clip", lambda c, m: c.grad_clip, "silent", "trainer.gradient_clip_val"),
    Item("mixed precision (CUDA)", lambda c, m: c.amp, "silent", "fp32 (Lightning default precision)"),
    Item("flip probability", lambda c, m: c.flip_prob, "silent ('random horizontal flips')", "randint(2) per item"),
    Item("flip", lambda c, m: m.flip, "'flips along the x-axis'", "negate x of posed xyz + normals"),
    Item("N_g, long dress", lambda c, m: _n_gen(c, "longdress"), "supp.: 32768", "num_points: 16384, set per run"),
    Item("N_g, skirt / dress", lambda c, m: _n_gen(c, "skirt"), "supp.: 16384", "generator.num_points"),
    Item("local pose code M_p", lambda c, m: m.local_encoder.out_dim, "supp.: M_p = 256", "dim_pose_code 128"),
    Item("generator anchor", lambda c, m: m.generator.anchor, "silent", "absolute posed xyz in a tanh box"),
    Item("condition points per part", lambda c, m: "2048 (shards)", "supp.: 2048", "gen_part 2048"),
    Item("condition sampling", lambda c, m: m.condition_sampling, "'uniformly sample'", "re-sampled per item (≈ pool)"),
    Item("condition normals", lambda c, m: m.condition_normals, "silent", "posed face normals"),
    Item("body-point normals", lambda c, m: m.body_normals, "silent", "canonical face normals"),
    Item("unclothed normals", lambda c, m: m.unclothed_normals, "'replicate'", "predicted (residual zeroed)"),
    Item("λ_cd", lambda c, m: c.loss.chamfer, "1e4", "lambda_cd"),
    Item("Chamfer model→scan", lambda c, m: c.loss.chamfer_m2s, "Eq. L_cd: point", "point-to-plane (POP)"),
    Item("λ_n", lambda c, m: c.loss.normal, "1.0", "lambda_nml"),
    Item("λ_n before start epoch", lambda c, m: c.loss.normal_warmup, "'only activate' (0)", "1e-6"),
    Item("normal loss start epoch", lambda c, m: c.loss.normal_start_epoch, "400", "epoch_start_nml"),
    Item("normal L1 reduction", lambda c, m: c.loss.normal_reduction, "Eq. L_n: ‖·‖₁ (sum)", "l1_loss mean(-1)"),
    Item("normal loss bidirectional", lambda c, m: c.loss.bidirectional_normal, "Eq. L_n: pred→GT", "True"),
    Item("λ_rd", lambda c, m: c.loss.residual, "2e3", "lambda_reg 1e4"),
    Item("residual term", lambda c, m: c.loss.residual_form, "mean_d ‖r_c‖²", "mean (R r)² over u + d"),
    Item("λ_rg", lambda c, m: c.loss.code, "1", "lambda_latent_local/global 1"),
    Item("code term", lambda c, m: c.loss.code_form, "mean_d ‖z_i‖² + ‖h‖²", "mean z² + mean h²"),
    Item("λ_col", lambda c, m: c.loss.collision, "2e-2", "lambda_collision 0.025"),
    Item("collision term", lambda c, m: c.loss.collision_form, "mean max(ε − d, 0)", "Σ −d (d < −thr) / B"),
    Item("collision ε / threshold (m)", lambda c, m: c.loss.collision_threshold, "ε not stated", "0.005"),
    Item("residual scale", lambda c, m: m.residual_scale, "silent", "residual_scaling 0.01"),
    Item("garment-code init std", lambda c, m: m.code_init_std, "silent", "normal_(0, 0.01)"),
)


def preset_value(item: Item, preset: str) -> Any:
    """The value of `item` in the train preset `preset` (its model config at the default garment)."""
    cfg = TrainConfig.from_preset(preset)
    return item.get(cfg, cfg.get_model_config())


def preset_rows(presets: tuple[str, ...] = COMPARED) -> list[dict[str, Any]]:
    """One dict per item: name, the value per preset, the two sources."""
    return [
        {"item": it.name, **{p: preset_value(it, p) for p in presets}, "paper says": it.paper_source,
         "official code": it.official_source}
        for it in ITEMS
    ]  # fmt: skip


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return "–" if v is None else str(v)


def preset_markdown() -> str:
    """The paper / official / ours table in Markdown; a value differing from `official` is in bold."""
    head = ["item", *COMPARED, "paper says", "official code"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in preset_rows():
        vals = [_fmt(row[p]) if row[p] == row["official"] or p == "official" else f"**{_fmt(row[p])}**"
                for p in COMPARED]  # fmt: skip
        lines.append("| " + " | ".join([row["item"], *vals, row["paper says"], row["official code"]]) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(preset_markdown(), end="")
