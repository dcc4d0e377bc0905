"""`freecloth preprocess all` and the executor options (no Ray needed: the local executor), and the local fork
pool's retry / one-line failure contract, which the Ray executor shares (tests/test_ray.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.engine.executors import LocalExecutor, TaskFailed, make_executor
from pipeline.errors import FreeclothError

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
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(FreeclothError, match=r"Ray is not installed \(pip install 'freecloth\[ray\]'\)"):
        RayExecutor().start()
