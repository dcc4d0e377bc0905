"""The part encoder's batch-normalised global code: what batch 2 does to train vs eval predictions, and the options
that replace the batch statistics (`part_encoder.global_norm`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from model.eval.batchstats import train_eval_gap
from model.net.config import ModelConfig, PartEncoderConfig
from model.net.encoders import GlobalPointNet, _head_norm
from model.train.config import TrainConfig, batch_norm_warning
from model.train.loop import train
from pipeline.errors import FreeclothError


def _run(shards: Path, out: Path, batch: int, norm: str, steps: int = 24) -> Path:
    cfg = TrainConfig.from_preset("tiny").with_overrides(
        {
            "device": "cpu",
            "epochs": 100,
            "batch_size": batch,
            "checkpoint_every": 0,
            "log_every": 50,
            "model": {"part_encoder": {"global_norm": norm}},
        }
    )
    train(cfg, shards, out, stop_after=steps)
    return out


def test_batch_norm_of_two_items_is_a_binary_code() -> None:
    torch.manual_seed(0)
    net = GlobalPointNet(6, (16, 32), 32, True, 4, "batch").train()
    code = net(torch.randn(2, 200, 6))
    # per channel the two items become ±|d| / sqrt(d² + 4 eps) (d their difference), then ReLU: one 0, one ≈ 1
    low, high = code.sort(dim=0).values
    assert torch.all(low == 0) and float((high > 0.9).float().mean()) > 0.9 and torch.all(high <= 1)
    net.eval()
    assert len(torch.unique(net(torch.randn(2, 200, 6)).round(decimals=2))) > 4  # continuous in evaluation
    x = torch.randn(2, 32)
    for norm in ("group", "none"):  # the head's norm alone: an item's code never depends on the other items
        head = _head_norm(norm, 32).train()
        assert torch.allclose(head(x)[:1], head(x[:1]), atol=1e-6)
    head = _head_norm("batch", 32).train()
    assert not torch.allclose(head(x)[:1], head(torch.stack([x[0], -x[1]]))[:1], atol=1e-3)


def test_global_norm_is_validated_and_counted_alike() -> None:
    with pytest.raises(FreeclothError, match=r"part_encoder\.global_norm"):
        ModelConfig.from_dict({**ModelConfig.tiny().to_dict(), "part_encoder": {"global_norm": "layer"}})
    p = PartEncoderConfig()
    counts = {
        n: sum(x.numel() for x in GlobalPointNet(6, p.global_mlp, p.global_out, True, 16, n).parameters())
        for n in ("batch", "group")
    }
    assert counts["batch"] == counts["group"]  # both: a scale and a shift per channel


def test_warning_names_the_batch_the_layer_needs() -> None:
    cfg = TrainConfig.from_preset("tiny").with_overrides({"batch_size": 2})
    msg = batch_norm_warning(cfg)
    assert msg is not None and "batch_size 2" in msg and "global_norm" in msg
    assert batch_norm_warning(cfg.with_overrides({"batch_size": 8})) is None
    assert batch_norm_warning(cfg.with_overrides({"deform_only": True})) is None
    assert batch_norm_warning(cfg.with_overrides({"model": {"part_encoder": {"global_norm": "group"}}})) is None


def test_batch_two_opens_a_train_eval_gap_that_group_norm_closes(demo_shards: Any, tmp_path: Path) -> None:
    gaps = {}
    for norm in ("batch", "group"):
        run = _run(Path(demo_shards), tmp_path / norm, 2, norm)
        gaps[norm] = train_eval_gap(run, batches=3, settle=True)
        print(norm, gaps[norm])
    assert gaps["batch"]["gen_shift"] > 3 * gaps["group"]["gen_shift"]


def test_train_command_warns_before_training_at_a_small_batch(demo_shards: Any, tmp_path: Path) -> None:
    from rich.console import Console
    from test_train import _Cache, _fake_dag

    from commands.train import train_command
    from pipeline.io import write_json

    for batch, warned in ((2, True), (8, False)):
        cfg_file = tmp_path / f"b{batch}.json"
        write_json(cfg_file, {"batch_size": batch})
        con = Console(record=True, width=400)
        train_command(
            subject="demo",
            preset="tiny",
            config=cfg_file,
            dry_run=True,
            cache=_Cache(tmp_path),
            run_dag=_fake_dag(Path(demo_shards)),
            console=con,
            device="cpu",
        )
        text = con.export_text()
        assert (f"warning: batch_size {batch}: the generator's part encoder" in text) is warned


def test_settled_checkpoint_keeps_the_weights_and_averages_the_batch_statistics(
    demo_shards: Any, tmp_path: Path
) -> None:
    from model.eval.batchstats import settled_checkpoint
    from model.train.checkpoints import CHECKPOINT, build_model, load_checkpoint
    from model.train.data import FrameDataset, collate

    run = _run(Path(demo_shards), tmp_path / "run", 2, "batch", steps=3)
    info = settled_checkpoint(run, tmp_path / "settled")
    old, new = load_checkpoint(run / CHECKPOINT), load_checkpoint(tmp_path / "settled" / CHECKPOINT)
    assert info["batch_size"] == 2 and info["frames"] == 2 * info["batches"] > 0
    stats = [k for k in old["model"] if k.endswith(("running_mean", "running_var"))]
    weights = [k for k in old["model"] if k not in stats and not k.endswith("num_batches_tracked")]
    assert stats and all(torch.equal(old["model"][k], new["model"][k]) for k in weights)
    assert any(not torch.allclose(old["model"][k], new["model"][k]) for k in stats)
    # independently: the input of the generator's global-code BatchNorm, per batch, through a hook on the trained
    # weights in train mode; the settled running mean is the mean of the batch means
    model = build_model(TrainConfig.model_validate(old["config"]), old["shards"], "cpu")
    model.load_state_dict(old["model"])
    name, bn = next(
        (n, m) for n, m in model.named_modules() if isinstance(m, torch.nn.BatchNorm1d) and "part_encoder" in n
    )
    means: list[torch.Tensor] = []
    bn.register_forward_hook(lambda m, inp, out: means.append(inp[0].detach().transpose(0, 1).flatten(1).mean(1)))
    ds = FrameDataset(old["shards"], "train", {"verts": ("xyz", "transform")})
    model.train()
    with torch.no_grad():
        for s in range(0, info["frames"], 2):
            b = collate([ds[i] for i in range(s, s + 2)])
            model(b["verts_xyz"], b["verts_transform"])
    want = torch.stack(means).mean(0)
    assert torch.allclose(new["model"][f"{name}.running_mean"], want, atol=1e-5)
