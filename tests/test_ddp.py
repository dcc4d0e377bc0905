"""`freecloth train` under torchrun (DDP, gloo on CPU, `model.train.distributed`): the per-rank share of the batches,
BatchNorm over the global batch, 2 processes against 1 with the same global batch, rank-0-only files, and resume
across a changed world size (1 -> 2 -> 1 processes).

Tolerance of the loss match: a step taken from the same weights matches to 1e-4 relative (measured 6e-6 to 7e-6;
one process with 2 torch threads instead of 1 differs from itself by as much). Later steps are not compared: float32
noise is amplified by training — the tiny model's BatchNorm over a global batch of 2 frames is ill-conditioned, and
one process with 2 threads instead of 1 is itself 0.03-13 % off within 6 steps (benchmarks/scale.py prints both).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from torch import nn

from commands.train import make_config
from model.train.distributed import GlobalBatchNorm1d, World, global_batchnorm
from model.train.loop import train
from pipeline.errors import FreeclothError

ROOT = Path(__file__).resolve().parents[1]


def test_each_rank_takes_its_share_of_every_global_batch() -> None:
    batches = [[3, 2, 5], [4, 0, 1, 6], [7, 8]]
    shares = [World(r, 3).local_batches(batches) for r in range(3)]
    for k, b in enumerate(batches):
        got = [s[k] for s in shares]
        assert sorted(i for g in got for i in g) == sorted(b)  # every frame once, on one rank
        assert got == [b[r::3] for r in range(3)]
    # DDP averages the ranks' gradients: scaled per-frame means average to the global batch's mean
    sizes = [len(s[1]) for s in shares]
    assert sum(World(r, 3).loss_scale(n, 4) for r, n in enumerate(sizes)) / 3 == pytest.approx(1.0)


def test_resume_position_maps_across_world_sizes(tmp_path) -> None:
    """5 frames in batches of 2: one process runs [2, 2, 1], two processes [2, 3] (every rank needs a frame)."""
    ckpt = tmp_path / "last.pt"
    assert World(0, 2).resume_batch(1, 1, 5, 2, 1, ckpt) == 1  # after frames 0-1 either way
    assert World(0, 1).resume_batch(1, 2, 5, 2, 1, ckpt) == 1
    assert World(0, 2).resume_batch(2, 2, 5, 2, 1, ckpt) == 2  # same world: as saved
    with pytest.raises(FreeclothError, match=r"last\.pt: saved by 1 processes inside an epoch .* resume with 1"):
        World(0, 2).resume_batch(2, 1, 5, 2, 1, ckpt)  # after 4 frames: inside the 2-process batch [2, 3, 4]


# ------------------------------------------------------------------------------- BatchNorm over the global batch
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bn_net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(3, 8), nn.BatchNorm1d(8), nn.ReLU(), nn.Linear(8, 2))


def _bn_step(net: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """One loss on frames x (B, N, 3): BatchNorm over all points of the batch, per-frame means."""
    b = x.shape[0]
    return net(x.reshape(-1, 3)).reshape(b, -1).square().mean(1).sum()


def _bn_worker(rank: int, port: int, out: str) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    net = global_batchnorm(_bn_net())
    x = torch.randn(4, 20, 3, generator=torch.Generator().manual_seed(1))[rank::2].requires_grad_(True)
    _bn_step(net, x).backward()
    for p in net.parameters():  # the gradient of the sum of both ranks' losses
        dist.all_reduce(p.grad)
    bn = net[1]
    torch.save({"x": x.grad, "params": [p.grad for p in net.parameters()], "stats": [bn.running_mean,
               bn.running_var]}, f"{out}/{rank}.pt")  # fmt: skip
    dist.destroy_process_group()


def test_global_batchnorm_equals_batchnorm_over_the_whole_batch(tmp_path) -> None:
    # fork: the children inherit the imported torch (spawn would import it again, seconds on a busy machine)
    mp.start_processes(_bn_worker, args=(_free_port(), str(tmp_path)), nprocs=2, start_method="fork")
    net = _bn_net()
    x = torch.randn(4, 20, 3, generator=torch.Generator().manual_seed(1)).requires_grad_(True)
    _bn_step(net, x).backward()
    for rank in range(2):
        got = torch.load(tmp_path / f"{rank}.pt")
        torch.testing.assert_close(got["x"], x.grad[rank::2], rtol=1e-5, atol=1e-7)
        for g, p in zip(got["params"], net.parameters(), strict=True):
            torch.testing.assert_close(g, p.grad, rtol=1e-5, atol=1e-5)  # the bias before BN: 0 up to rounding
        torch.testing.assert_close(got["stats"][0], net[1].running_mean)
        torch.testing.assert_close(got["stats"][1], net[1].running_var)
    assert isinstance(global_batchnorm(_bn_net())[1], GlobalBatchNorm1d)
    assert set(global_batchnorm(_bn_net()).state_dict()) == set(_bn_net().state_dict())  # checkpoints interchange


# ------------------------------------------------------------------------------------------- torchrun end to end
def _steps(run: Path) -> list[dict]:
    return [r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if r["kind"] == "step"]


def _torchrun(args: list[str], cache: Path, manifests: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, FREECLOTH_CACHE=str(cache), FREECLOTH_MANIFESTS=str(manifests), OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "cli", "-q"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)


def test_two_processes_match_one_and_resume_across_world_sizes(demo_pipeline, demo_shards, tmp_path) -> None:
    cfg = make_config("tiny", epochs=1, device="cpu")  # 6 train frames, batch 2: 3 steps per epoch
    run, ref = tmp_path / "run", tmp_path / "ref"
    train(cfg, demo_shards, run, subject="test-skirt", stop_after=1)  # 1 process: step 1
    shutil.copytree(run, ref)
    train(cfg, demo_shards, ref, resume=True, subject="test-skirt", stop_after=2)  # 1 process: step 2

    r = _torchrun(["train", "test-skirt", "--preset", "tiny", "--device", "cpu", "--resume", "--run-dir", str(run)],
                  demo_pipeline["cache"].root, demo_pipeline["manifest"].parent)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.count("trained to step 3") == 1  # rank 0 alone prints
    got, want = _steps(run), _steps(ref)
    assert [s["step"] for s in got] == [1, 2, 3]  # one row per step: rank 0 alone writes metrics
    g, w = got[1], want[1]  # step 2: 2 processes with 1 frame each vs 1 process with both, from the same weights
    assert g["frames"] == w["frames"] and g["flips"] == w["flips"] == 1  # the same global batch, one frame flipped
    for key in ("loss", "chamfer", "normal", "residual", "code", "collision"):
        np.testing.assert_allclose(g[key], w[key], rtol=1e-4, err_msg=key)
    assert np.isfinite(got[2]["loss"]) and got[2]["loss"] < got[0]["loss"]
    # the run's files and the marker the command writes (commands.train.RUN_MARKER): no per-rank leftovers
    assert sorted(p.name for p in run.iterdir()) == [".freecloth-run.json", "config.json", "last.pt", "metrics.jsonl"]

    res = train(cfg.with_overrides({"epochs": 2}), demo_shards, run, resume=True, subject="test-skirt", stop_after=4)
    assert (res.step, res.epoch, len(res.losses)) == (4, 1, 1)  # the 2-process checkpoint, resumed by 1 process
    assert [s["step"] for s in _steps(run)] == [1, 2, 3, 4]
