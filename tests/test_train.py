"""Training: exact resume, checkpoints and their refusals, metrics, the `tiny` preset learning on CPU, the `train`
command (dry-run parameter report, config files, errors)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch
from test_freecloth_model import session_synthetic_shards

from commands.train import make_config, train_command
from model.net.config import ModelConfig
from model.net.counts import parameter_counts
from model.train.checkpoints import CHECKPOINT, load_checkpoint, load_model
from model.train.config import TrainConfig
from model.train.data import TRAIN_COLUMNS, FrameDataset, collate
from model.train.loop import METRICS, train
from model.train.schedule import epoch_batches, epoch_order, step_flips
from pipeline.errors import FreeclothError
from pipeline.io import read_json, write_json


@pytest.fixture(scope="session")
def shards(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The lead's real `demo_shards` artifact when tests/conftest.py provides it, else the synthetic one."""
    try:
        return Path(request.getfixturevalue("demo_shards"))
    except pytest.FixtureLookupError:
        return session_synthetic_shards(tmp_path_factory, request.getfixturevalue("body_model"))


@pytest.fixture(scope="session")
def small_shards(tmp_path_factory: pytest.TempPathFactory, body_model: Any) -> Path:
    """Synthetic shards (fast, controlled): 6 training frames, 2 test frames (read-only)."""
    return session_synthetic_shards(tmp_path_factory, body_model)


def _cfg(**over: Any) -> TrainConfig:
    base = {"device": "cpu", "epochs": 2, "batch_size": 3, "checkpoint_every": 0, "log_every": 1}
    return TrainConfig.from_preset("tiny").with_overrides({**base, **over})


def _state(run: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(run / CHECKPOINT)["model"]


def _max_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].double() - b[k].double()).abs().max()) if a[k].numel() else 0.0 for k in a)


def _rows(run: Path, kind: str = "step") -> list[dict[str, Any]]:
    return [r for r in map(json.loads, (run / METRICS).read_text().splitlines()) if r["kind"] == kind]


# ------------------------------------------------------------------------------------------------ data order


def test_data_order_and_flips_are_functions_of_seed_and_step() -> None:
    a, b = epoch_order(7, 3, 0), epoch_order(7, 3, 1)
    assert sorted(a.tolist()) == list(range(7)) and not np.array_equal(a, b)
    assert np.array_equal(a, epoch_order(7, 3, 0))
    batches = epoch_batches(a, 3, min_batch=2)
    assert [len(x) for x in batches] == [3, 4]  # the trailing single frame joins the previous batch
    assert sorted(i for bt in batches for i in bt) == list(range(7))
    assert torch.equal(step_flips(0, 5, 8, 0.5), step_flips(0, 5, 8, 0.5))
    flips = torch.stack([step_flips(0, s, 8, 0.5) for s in range(200)])
    assert 0.4 < float(flips.float().mean()) < 0.6
    assert not step_flips(0, 5, 8, 0.0).any() and step_flips(0, 5, 8, 1.0).all()


# ------------------------------------------------------------------------------------------------------ resume


def test_resume_is_exact(small_shards: Path, tmp_path: Path) -> None:
    straight = tmp_path / "straight"
    train(_cfg(epochs=2), small_shards, straight)
    # 1 epoch, then resume for the second
    split = tmp_path / "split"
    first = train(_cfg(epochs=1), small_shards, split)
    assert first.epoch == 1
    ck = load_checkpoint(split / CHECKPOINT)
    assert (ck["epoch"], ck["batch_in_epoch"]) == (1, 0)
    second = train(_cfg(epochs=2), small_shards, split, resume=True)
    assert second.epoch == 2 and second.step == load_checkpoint(straight / CHECKPOINT)["step"]
    diff = _max_diff(_state(straight), _state(split))
    print(f"\nresume 2 vs 1+1 epochs: max |Δweight| = {diff:.3g}")
    assert diff <= 1e-6
    # the optimiser state and the logged losses agree too
    opt_a = load_checkpoint(straight / CHECKPOINT)["optimizer"]["state"]
    opt_b = load_checkpoint(split / CHECKPOINT)["optimizer"]["state"]
    assert max(float((opt_a[k]["exp_avg"] - opt_b[k]["exp_avg"]).abs().max()) for k in opt_a) <= 1e-6
    la = [r["loss"] for r in _rows(straight)]
    lb = [r["loss"] for r in _rows(split)]
    np.testing.assert_allclose(lb, la, rtol=1e-6)
    # stopping inside an epoch (time-boxed run) and resuming is exact as well
    mid = tmp_path / "mid"
    part = train(_cfg(epochs=2, checkpoint_every=2), small_shards, mid, stop_after=3)
    ck = load_checkpoint(mid / CHECKPOINT)
    assert part.step == 3 and ck["step"] == 3 and (ck["epoch"], ck["batch_in_epoch"]) == (1, 1)
    train(_cfg(epochs=2, checkpoint_every=2), small_shards, mid, resume=True)
    assert _max_diff(_state(straight), _state(mid)) <= 1e-6


def test_checkpoint_contents_and_load_model(small_shards: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    res = train(_cfg(epochs=1), small_shards, run, subject="synthetic-skirt")
    ck = load_checkpoint(run / CHECKPOINT)
    for key in ("model", "optimizer", "scaler", "epoch", "step", "config", "model_config", "cutmap_key", "rng"):
        assert key in ck, key
    assert ck["cutmap_key"] == read_json(small_shards / "subject.json")["cutmap_key"]
    assert set(ck["rng"]) >= {"torch", "numpy", "python"}
    assert ck["step"] == res.step == len(epoch_batches(np.arange(6), 3, 2)) == 2
    assert ModelConfig.from_dict(ck["model_config"]) == ModelConfig.tiny()
    meta = read_json(run / "config.json")
    assert meta["subject"] == "synthetic-skirt" and meta["parameters"]["total"] > 0
    # a reloaded model predicts what the trained one would
    model = load_model(run)
    ds = FrameDataset(small_shards, "test", TRAIN_COLUMNS)
    batch = collate([ds[0], ds[1]])
    a = model.predict(batch["verts_xyz"], batch["verts_transform"])
    b = load_model(run, small_shards).predict(batch["verts_xyz"], batch["verts_transform"])
    assert torch.equal(a.points, b.points)
    # metrics: one row per step, one per epoch, all terms present, valid JSON
    rows = _rows(run)
    assert [r["step"] for r in rows] == list(range(1, res.step + 1))
    assert {"chamfer", "normal", "residual", "code", "collision", "m2s", "s2m", "grad_norm"} <= set(rows[0])
    assert len(_rows(run, "epoch")) == 1


def test_resume_refusals(small_shards: Path, tmp_path: Path) -> None:
    with pytest.raises(FreeclothError, match="nothing to resume"):
        train(_cfg(), small_shards, tmp_path / "empty", resume=True)
    run = tmp_path / "run"
    train(_cfg(epochs=1), small_shards, run)
    with pytest.raises(FreeclothError, match="different config: lr_deformer"):
        train(_cfg(epochs=2, lr_deformer=1e-2), small_shards, run, resume=True)
    # same frames, another cut map: refuse
    other = tmp_path / "other-shards"
    shutil.copytree(small_shards, other)
    meta = read_json(other / "subject.json")
    write_json(other / "subject.json", {**meta, "cutmap_key": "0123456789abcdef-different"})
    with pytest.raises(FreeclothError, match=r"cut map .* start a new run"):
        train(_cfg(epochs=2), other, run, resume=True)


def test_deform_only_trains_without_generator_terms(small_shards: Path, tmp_path: Path) -> None:
    run = tmp_path / "ablation"
    res = train(_cfg(epochs=1, deform_only=True), small_shards, run)
    rows = _rows(run)
    assert rows and all("collision" not in r for r in rows)
    assert not any(k.startswith(("generator", "part_encoder")) for k in load_checkpoint(run / CHECKPOINT)["model"])
    assert np.isfinite(res.losses).all()


def test_dataloader_workers_do_not_change_training(small_shards: Path, tmp_path: Path) -> None:
    train(_cfg(epochs=2), small_shards, tmp_path / "w0")
    train(_cfg(epochs=2, num_workers=2), small_shards, tmp_path / "w2")  # persistent workers across epochs
    assert _max_diff(_state(tmp_path / "w0"), _state(tmp_path / "w2")) == 0.0


# ------------------------------------------------------------------------------------------------- learning


def test_tiny_preset_lowers_the_loss_on_cpu(shards: Path, tmp_path: Path) -> None:
    cfg = TrainConfig.from_preset("tiny").with_overrides({"device": "cpu"})
    res = train(cfg, shards, tmp_path / "tiny")
    first, last = res.epoch_losses[0], res.epoch_losses[-1]
    assert len(res.epoch_losses) == cfg.epochs and all(np.isfinite(res.epoch_losses))
    assert last <= 0.7 * first  # step time lives in benchmarks/train_step.py, not in a test


# ---------------------------------------------------------------------------------------------------- command


class _Cache:
    def __init__(self, root: Path) -> None:
        self.root = root


def _fake_dag(shards_dir: Path) -> Any:
    def run_dag(subject_id: str, targets: list[str]) -> dict[str, Any]:
        assert targets == ["shards"]
        art = SimpleNamespace(path=shards_dir, key="k" * 64)
        return {
            "subject": SimpleNamespace(id=subject_id),
            "results": {"shards": SimpleNamespace(artifact=art, key=art.key)},
            "cache": None,
        }

    return run_dag


def test_dry_run_reports_parameter_counts(small_shards: Path, tmp_path: Path) -> None:
    from rich.console import Console

    con = Console(record=True, width=200)
    report = train_command(
        subject="synthetic-skirt",
        preset="tiny",
        dry_run=True,
        cache=_Cache(tmp_path),
        run_dag=_fake_dag(small_shards),
        console=con,
        device="cpu",
    )
    assert isinstance(report, dict)
    text = con.export_text()
    cols = list(report)
    assert cols[0].startswith("tiny @ subject") and "SMPL-X" in cols[1] and "anny" in cols[2]
    smplx, anny = report[cols[1]], report[cols[2]]
    paper = parameter_counts(ModelConfig.official())
    assert smplx == {k: paper[k] for k in smplx}
    assert abs(smplx["networks"] / 10.83e6 - 1) <= 0.10 and abs(smplx["total"] / 10.83e6 - 1) <= 0.10
    assert anny["garment_codes"] == 13348 * 64 + 64 and anny["networks"] == smplx["networks"]
    assert report[cols[0]]["total"] < smplx["total"] / 50
    assert "10.83 M" in text and "generated" in text
    assert not (tmp_path / "runs").exists()  # nothing trained
    deform = train_command(
        subject="s",
        preset="paper",
        ablation="deform-only",
        dry_run=True,
        cache=_Cache(tmp_path),
        run_dag=_fake_dag(small_shards),
    )
    assert isinstance(deform, dict) and list(deform.values())[1]["generator"] == 0
    assert list(deform.values())[1]["networks"] == paper["local_encoder"] + paper["decoder"]


def test_train_command_trains_and_resumes(small_shards: Path, tmp_path: Path) -> None:
    conf = tmp_path / "over.yaml"
    conf.write_text("epochs: 1\nbatch_size: 3\nloss:\n  collision: 0.05\n")
    kw: dict[str, Any] = {"cache": _Cache(tmp_path), "run_dag": _fake_dag(small_shards), "device": "cpu"}
    res = train_command(subject="subj", preset="tiny", config=conf, **kw)
    run = tmp_path / "runs" / "subj-tiny"
    assert getattr(res, "run_dir", None) == run and (run / CHECKPOINT).is_file()
    stored = TrainConfig.model_validate(load_checkpoint(run / CHECKPOINT)["config"])
    assert (stored.batch_size, stored.loss.collision, stored.epochs) == (3, 0.05, 1)
    with pytest.raises(FreeclothError, match="holds a trained run"):
        train_command(subject="subj", preset="tiny", **kw)
    # resume without --config continues with the stored config; --epochs extends it
    res2 = train_command(subject="subj", preset="tiny", resume=True, epochs=2, **kw)
    assert getattr(res2, "epoch", None) == 2
    assert TrainConfig.model_validate(load_checkpoint(run / CHECKPOINT)["config"]).batch_size == 3


def test_train_command_errors(small_shards: Path, tmp_path: Path) -> None:
    kw: dict[str, Any] = {"cache": _Cache(tmp_path), "run_dag": _fake_dag(small_shards)}
    with pytest.raises(FreeclothError, match="unknown preset 'huge'"):
        train_command(subject="s", preset="huge", **kw)
    bad = tmp_path / "bad.yaml"
    bad.write_text("epochs: 3\nlearning_rate: 0.1\n")
    with pytest.raises(FreeclothError, match=r"bad\.yaml: learning_rate: unknown key"):
        train_command(subject="s", preset="tiny", config=bad, **kw)
    bad.write_text("model:\n  decoder:\n    width: 3\n")
    with pytest.raises(FreeclothError, match=r"bad\.yaml: model: .*unknown key"):
        train_command(subject="s", preset="tiny", config=bad, **kw)
    bad.write_text("epochs: [1\n")
    with pytest.raises(FreeclothError, match=r"bad\.yaml: not valid YAML"):
        train_command(subject="s", preset="tiny", config=bad, **kw)
    with pytest.raises(FreeclothError, match="config file not found"):
        train_command(subject="s", preset="tiny", config=tmp_path / "missing.json", **kw)
    with pytest.raises(FreeclothError, match="unknown ablation"):
        train_command(subject="s", preset="tiny", ablation="no-legs", **kw)
    with pytest.raises(FreeclothError, match="nothing to resume"):
        train_command(subject="s", preset="tiny", resume=True, device="cpu", **kw)
    if not torch.cuda.is_available():
        with pytest.raises(FreeclothError, match="'cuda' requested"):
            train_command(subject="s", preset="tiny", device="cuda", **kw)


def test_config_precedence(tmp_path: Path) -> None:
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"seed": 5, "device": "cpu", "epochs": 7}))
    cfg = make_config("tiny", f)
    assert (cfg.seed, cfg.device, cfg.epochs) == (5, "cpu", 7)
    cfg = make_config("tiny", f, epochs=3, seed=2, device="cuda" if torch.cuda.is_available() else "cpu")
    assert (cfg.seed, cfg.epochs) == (2, 3)
    assert make_config("paper").epochs == 1000 and make_config("paper").batch_size == 8
    assert make_config("tiny", ablation="deform-only").run_name == "tiny-deform-only"


def test_ray_progress_follows_only_new_whole_lines_of_metrics(tmp_path: Path) -> None:
    """The `--executor ray` driver's bar: starts past a resumed run's lines, reads each poll only what was appended,
    and leaves a half-written line for the next poll."""
    from commands.train import _MetricsFollower

    path = tmp_path / "metrics.jsonl"
    path.write_text(json.dumps({"kind": "step", "step": 9, "epoch": 0, "loss": 9.0}) + "\n")
    follow = _MetricsFollower(path, "train", None)
    step = lambda: follow.progress.tasks[0].fields["step"]  # noqa: E731
    follow()
    assert step() == "starting"  # the old run's line is not this run's progress
    line = json.dumps({"kind": "step", "step": 10, "epoch": 1, "loss": 2.5})
    with path.open("a") as f:
        f.write(json.dumps({"kind": "epoch", "step": 10}) + "\n" + line[:12])
    follow()
    assert step() == "starting" and follow.offset == path.stat().st_size - 12
    with path.open("a") as f:
        f.write(line[12:] + "\n")
    follow()
    assert step() == "step 10 ep 1 loss 2.5" and follow.offset == path.stat().st_size
