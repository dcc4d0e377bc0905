"""Ctrl-C and SIGTERM (issue 24): one line saying what was interrupted, what was kept and the command to go on; exit
130 / 143; training checkpoints at the step boundary so that `--resume` continues; an interrupted export leaves the
target as it was."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from model.train.checkpoints import CHECKPOINT, load_checkpoint

ROOT = Path(__file__).resolve().parents[1]


def _env(cache: Path, manifests: Path) -> dict[str, str]:
    env = dict(os.environ, FREECLOTH_CACHE=str(cache), FREECLOTH_MANIFESTS=str(manifests), COLUMNS="250")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _wait_for(cond, what: str, limit_s: float = 900.0) -> None:
    """Poll until `cond()` (an event, not a duration under test); fail after a generous limit."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > limit_s:
            pytest.fail(f"never happened: {what}")
        time.sleep(0.1)


def _steps(metrics: Path) -> list[dict]:
    if not metrics.is_file():
        return []
    rows = []
    for line in metrics.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            continue
    return [r for r in rows if r.get("kind") == "step"]


@pytest.mark.parametrize("sig,code,name", [(signal.SIGINT, 130, "Ctrl-C"), (signal.SIGTERM, 143, "SIGTERM")])
def test_interrupted_train_checkpoints_says_so_and_resumes(demo_pipeline, tmp_path: Path, sig, code, name) -> None:
    """Interrupted before its first periodic checkpoint (checkpoint_every 0): the run still has last.pt at the step
    it reached, the line names it and the resume command, and that command continues from it."""
    cfg = tmp_path / "c.yaml"
    cfg.write_text("batch_size: 3\ncheckpoint_every: 0\nnum_workers: 0\nlog_every: 1\n")
    run = tmp_path / "run"
    env = _env(demo_pipeline["cache"].root, demo_pipeline["manifest"].parent)
    args = [sys.executable, str(ROOT / "cli.py"), "-q", "train", "test-skirt", "--config", str(cfg), "--epochs", "500",
            "--device", "cpu", "--run-dir", str(run)]  # fmt: skip
    p = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    _wait_for(lambda: len(_steps(run / "metrics.jsonl")) >= 1 or p.poll() is not None, "a first training step")
    p.send_signal(sig)
    _, err = p.communicate(timeout=300)
    assert p.returncode == code, err[-2000:]
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err and len(lines) == 1, err[-2000:]
    ckpt = load_checkpoint(run / CHECKPOINT)
    step = int(ckpt["step"])
    assert step >= 1 and step == len(_steps(run / "metrics.jsonl"))  # metrics up to the checkpoint, none after
    assert lines[0].startswith(f"interrupted ({name}): training in {run} at step {step} ")
    assert f"kept: {run / CHECKPOINT} at step {step}" in lines[0]
    resume = f"freecloth train test-skirt --preset tiny --run-dir {run} --resume"
    assert f"next: `{resume}` continues exactly" in lines[0]
    r = subprocess.run([sys.executable, str(ROOT / "cli.py"), "-q", *resume.split()[1:], "--epochs", "1"],
                       capture_output=True, text=True, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert int(load_checkpoint(run / CHECKPOINT)["step"]) >= step


def test_interrupted_export_leaves_the_target_as_it_was(demo_pipeline, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    code = (
        "import sys, time, commands.export as e\n"
        "orig = e._copy_hashed\n"
        "def slow(*a):\n"
        "    r = orig(*a); print('copied', flush=True); time.sleep(60); return r\n"
        "e._copy_hashed = slow\n"
        "import cli\n"
        "sys.argv = ['freecloth', '-q', 'export', 'test-skirt', sys.argv[1]]\n"
        "cli.main()\n"
    )
    env = _env(demo_pipeline["cache"].root, demo_pipeline["manifest"].parent)
    p = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=env, cwd=ROOT)  # fmt: skip
    assert p.stdout is not None and p.stdout.readline().strip() == "copied"
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 143
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines == [
        f"interrupted (SIGTERM): export of test-skirt to {out}; kept: {out} not created (the temp folder was removed); "
        "next: run the same command again"
    ]
    assert os.listdir(tmp_path) == []


def test_interrupted_stage_keeps_the_finished_ones_and_says_so(tmp_path: Path) -> None:
    """A stage interrupted midway leaves no temp folder; the line names it and
    the stages already cached; the next run does only the rest."""
    from types import SimpleNamespace

    from pydantic import BaseModel

    from pipeline.engine.cache import Cache, Pipeline, Stage
    from pipeline.errors import interrupt_line

    class P(BaseModel):
        a: int = 0

    calls: list[str] = []

    def run_a(ctx) -> dict:
        calls.append("a")
        (ctx.out_dir / "a.txt").write_text("a")
        return {}

    def run_b(ctx) -> dict:
        calls.append("b")
        (ctx.out_dir / "part.txt").write_text("half")
        if len(calls) < 3:
            raise KeyboardInterrupt
        (ctx.out_dir / "b.txt").write_text("b")
        return {}

    pipe = Pipeline([Stage("a", "1", (), lambda s: P(), run_a, outputs=("a.txt",)),
                     Stage("b", "1", ("a",), lambda s: P(), run_b, outputs=("b.txt",))])  # fmt: skip
    cache = Cache(tmp_path / "c")
    subject = SimpleNamespace(id="subj")
    with pytest.raises(KeyboardInterrupt) as e:
        pipe.run(subject, cache, ["b"])
    assert interrupt_line(e.value) == (
        "interrupted (Ctrl-C): stage b of subj; kept: the stages done are cached (a); the unfinished b left nothing; "
        "next: run the same command again (cached stages are not redone)"
    )
    assert os.listdir(cache.root / "tmp") == [] and not (cache.root / "artifacts" / "b").exists()
    res = pipe.run(subject, cache, ["b"])
    assert calls == ["a", "b", "b"] and res["a"].status == "cached" and res["b"].status == "ran"
