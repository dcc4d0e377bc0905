"""`freecloth preprocess all` and the executor options (no Ray needed: the local executor), and the local fork
pool's retry / one-line failure contract, which the Ray executor shares (tests/test_ray.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from pipeline.engine.batch import run_subjects
from pipeline.engine.cache import Cache, NullReporter, Pipeline, Stage, StageContext
from pipeline.engine.executors import LocalExecutor, TaskFailed, make_executor
from pipeline.errors import FreeclothError
from pipeline.io import write_json

ROOT = Path(__file__).resolve().parents[1]


def _cli(args: list[str], cache: Path, manifests: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, FREECLOTH_CACHE=str(cache), FREECLOTH_MANIFESTS=str(manifests))
    env.pop("RAY_ADDRESS", None)
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True, env=env)


def test_preprocess_all_reports_a_bad_manifest_in_one_line_and_builds_the_rest(demo_pipeline, tmp_path) -> None:
    manifests = tmp_path / "m"
    manifests.mkdir()
    (manifests / "test-skirt.yaml").write_text(demo_pipeline["manifest"].read_text())
    (manifests / "broken.yaml").write_text("id: broken\nsource: demo\nframes: {scan_points: -3}\n")
    cache = demo_pipeline["cache"].root
    r = _cli(["-q", "preprocess", "all"], cache, manifests)
    assert r.returncode == 1
    errors = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(errors) == 1 and errors[0].startswith("error: ") and "broken.yaml" in errors[0], r.stderr
    assert "Traceback" not in r.stderr
    rows = {line.split()[0]: line.split()[1] for line in r.stdout.splitlines() if line.startswith("  ")}
    assert rows == {"test-skirt": "cached"}
    assert "1 of 2 subjects built (local executor)" in r.stdout

    r = _cli(["-q", "preprocess", "all", "test-*"], cache, manifests)  # a glob over ids skips the broken one
    assert r.returncode == 0, r.stderr
    assert "1 of 1 subjects built" in r.stdout

    r = _cli(["preprocess", "all", "--executor", "dask"], cache, manifests)
    assert r.returncode == 1 and r.stderr.strip() == "error: --executor: unknown executor 'dask' (local, ray)"
    r = _cli(["preprocess", "subject", "test-skirt", "--ray-address", "auto"], cache, manifests)
    assert r.returncode == 0  # --ray-address is ignored without --executor ray (it may come from RAY_ADDRESS)


def test_make_executor_validates() -> None:
    assert make_executor("local", 3).workers == 3
    with pytest.raises(FreeclothError, match="--ray-address needs --executor ray"):
        make_executor("local", 2, "auto")
    ray_ex = make_executor("ray", 2, "ray://head:10001")
    assert ray_ex.address == "ray://head:10001" and ray_ex.num_cpus is None  # a cluster's CPUs are its own


def _square_or_fail(job: tuple[int, str]) -> int:
    i, marks = job
    tries = Path(marks) / f"{i}.tries"
    with open(tries, "a") as f:
        f.write("x")
    if i == 3 or (i == 1 and len(tries.read_text()) == 1):  # 3 always fails, 1 only on its first try
        raise RuntimeError(f"item {i} failed")
    return i * i


@pytest.mark.parametrize("workers", [1, 2])
def test_local_executor_retries_then_names_subject_stage_frame(tmp_path, workers: int) -> None:
    ex = LocalExecutor(workers, retries=1)
    labels = [f"frame {i}" for i in range(5)]
    ok = ex.map(_square_or_fail, [(i, str(tmp_path)) for i in (0, 1, 2, 4)], labels=labels)
    assert ok == [0, 1, 4, 16] and (tmp_path / "1.tries").read_text() == "xx"
    with pytest.raises(TaskFailed) as e:
        ex.map(_square_or_fail, [(i, str(tmp_path)) for i in range(5)], labels=labels, where="subject s, stage frames")
    assert str(e.value) == "subject s, stage frames, frame 3: RuntimeError: item 3 failed (2 tries)"
    assert (tmp_path / "3.tries").read_text() == "xx"


def test_ray_task_resources_and_a_missing_ray(monkeypatch) -> None:
    from types import SimpleNamespace

    from pipeline.engine.executors import RayExecutor

    ex = RayExecutor()
    sam, geometric = SimpleNamespace(backend="sam"), SimpleNamespace(backend="geometric")
    ex._gpus = 0.0  # a CPU-only cluster
    assert ex.resources("segment", sam) == {"num_cpus": 1.0}
    ex._gpus = 2.0
    assert ex.resources("segment", sam) == {"num_cpus": 1.0, "num_gpus": 1.0}  # the SAM encoder
    assert ex.resources("segment", geometric) == ex.resources("frames", sam) == {"num_cpus": 1.0}
    assert ex.train_resources("auto", 3) == {"num_cpus": 3.0, "num_gpus": 1.0}  # training asks for a GPU too
    assert ex.train_resources("cpu", 3) == {"num_cpus": 3.0}
    ex._gpus = 0.0
    assert ex.train_resources("auto", 0) == {"num_cpus": 1.0}
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(FreeclothError, match=r"Ray is not installed \(pip install 'freecloth\[ray\]'\)"):
        RayExecutor().start()


def test_an_unreachable_ray_address_is_one_line_at_once() -> None:
    """Ray retries an address nobody listens on for minutes; freecloth says so in one line within seconds."""
    import socket

    from pipeline.engine.executors import _check_reachable  # what RayExecutor.start runs before ray.init

    with socket.socket() as s:  # a port that was free a moment ago: nothing listens on it
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        for address in ("auto", None, f"127.0.0.1:{s.getsockname()[1]}"):  # left to Ray / reachable: no error
            if address and ":" in address:
                s.listen()
            _check_reachable(address)
    for address in (f"127.0.0.1:{port}", f"ray://127.0.0.1:{port}"):
        t0 = time.monotonic()
        with pytest.raises(FreeclothError) as e:
            _check_reachable(address)
        assert str(e.value) == f"--ray-address {address}: cannot connect (Connection refused)"
        assert time.monotonic() - t0 < 10


# ------------------------------------------------------------------------ local executor: subjects side by side
@dataclass
class _Subj:
    id: str
    folder: str


class _P(BaseModel):
    id: str
    folder: str


def _meet_stage(ctx: StageContext) -> dict[str, Any]:
    """Subjects 'a' and 'b' each wait for the other's mark: they finish only when they run at the same time.
    'bad' fails on frame 1 of its per-frame work."""
    me, root = ctx.params.id, Path(ctx.params.folder).parent
    (root / f"{me}.running").write_text(str(os.getpid()))
    ctx.reporter.stage_total("m", 2)
    if me == "bad":
        ctx.map(_square_or_fail, [(3, str(root))], labels=["frame 1"])
    other = {"a": "b", "b": "a"}.get(me)
    deadline = time.monotonic() + 6  # a fork starts in well under a second
    while other and not (root / f"{other}.running").exists():
        if time.monotonic() > deadline:
            raise RuntimeError(f"{me}: {other} never ran beside me")
        time.sleep(0.05)
    ctx.reporter.stage_advance("m", 2)
    write_json(ctx.out_dir / "out.json", {"pid": os.getpid()})
    return {}


def test_local_executor_runs_subjects_side_by_side_in_processes(tmp_path) -> None:
    pipe = Pipeline([Stage("m", "1", (), lambda s: _P(id=s.id, folder=s.folder), _meet_stage, ("out.json",))])
    cache = Cache(tmp_path / "cache")
    subjects = [_Subj(sid, str(tmp_path / sid)) for sid in ("a", "bad", "b")]

    class Rec(NullReporter):
        def __init__(self) -> None:
            self.done: dict[str, int] = {}

        def stage_advance(self, stage: str, n: int = 1) -> None:
            self.done[stage] = self.done.get(stage, 0) + n

    rec = Rec()
    out = {o.subject: o for o in run_subjects(pipe, subjects, cache, ["m"], LocalExecutor(2, retries=1), rec)}
    assert out["bad"].results is None
    assert out["bad"].error == "subject bad, stage m, frame 1: RuntimeError: item 3 failed (2 tries)"
    pids = {json.loads(out[s].results["m"].artifact.file("out.json").read_text())["pid"] for s in ("a", "b")}
    assert len(pids) == 2 and os.getpid() not in pids  # two forked subject processes, at the same time
    assert rec.done == {"a/m": 2, "b/m": 2}  # progress from the children reaches the parent's reporter
    assert sorted(p.name for p in (cache.root / "refs").iterdir()) == ["a", "b"]
    assert list((cache.root / "tmp").iterdir()) == []
    # parallel=1: one subject after another, so 'a' waits for 'b' in vain and fails in one line
    (tmp_path / "b.running").unlink()
    (tmp_path / "a.running").unlink()
    out = run_subjects(pipe, subjects[:1], Cache(tmp_path / "c2"), ["m"], LocalExecutor(2), rec, parallel=1)
    assert out[0].error == "subject a, stage m: RuntimeError: a: b never ran beside me"


def test_temp_folders_of_other_hosts_are_kept_until_old(tmp_path) -> None:
    """On a cluster's shared cache another node's pid cannot be checked from here: its temp folder is stale only
    when untouched for a day; this host's are checked by pid (dead -> stale), and pre-host names too."""
    from pipeline.engine.tmpnames import FOREIGN_TMP_STALE_S, HOST, parse_tmp_name

    cache = Cache(tmp_path / "cache")
    mine = cache.new_tmp("frames")
    assert parse_tmp_name(mine.name) == (HOST, os.getpid()) and "-@" in mine.name
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    tmp = cache.root / "tmp"
    names = {
        "mine_dead": f"old-frames-@{HOST}-{dead_pid}-0badc0de",
        "legacy_dead": f"frames-{dead_pid}-0badc0de",
        "foreign_fresh": f"frames-@node7.cluster-{os.getpid()}-00000001",
        "foreign_old": f"gc-frames-@node7.cluster-{dead_pid}-00000002",
    }
    for n in names.values():
        (tmp / n).mkdir()
    old = time.time() - FOREIGN_TMP_STALE_S - 60
    os.utime(tmp / names["foreign_old"], (old, old))
    assert parse_tmp_name(names["foreign_old"]) == ("node7.cluster", dead_pid)
    stale = {p.name for p in cache.stale_tmp()}
    assert stale == {names["mine_dead"], names["legacy_dead"], names["foreign_old"]}
    assert mine.name not in stale
