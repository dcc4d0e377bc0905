"""Preprocessing on Ray (`pipeline.engine.executors.RayExecutor`): the demo DAG's artifacts are hash-equal to the
local executor's; a failing per-frame task is retried, then reported in one line naming subject, stage and frame,
while the other subjects finish. One local Ray (2 CPUs) serves the whole file (its start-up costs seconds)."""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import make_cache
from pydantic import BaseModel

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[ray]'): Ray executor tests skipped")

from pipeline.dag import PIPELINE  # noqa: E402
from pipeline.engine.batch import run_subjects  # noqa: E402
from pipeline.engine.cache import Cache, NullReporter, Pipeline, Stage, StageContext  # noqa: E402
from pipeline.engine.executors import RayExecutor  # noqa: E402
from pipeline.io import write_json  # noqa: E402
from pipeline.subject import load_subject  # noqa: E402


@pytest.fixture(scope="session")
def ray_executor() -> Any:
    """A local Ray with 2 CPUs; this module's functions travel to the workers by value (tests/ is no package)."""
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ex = RayExecutor(num_cpus=2, retries=1, object_store_mb=256).start()
    yield ex
    ex.close()


def _hashes(art: Any) -> dict[str, str]:
    return {k: v["sha256"] for k, v in art.manifest["files"].items()}


def test_demo_artifacts_hash_equal_to_local_executor(demo_pipeline, ray_executor, tmp_path) -> None:
    """body (a per-subject stage task) and frames (a stage task fanning out per-frame tasks) built on Ray == the
    local fork pool's, file by file (the later stages run the same way as body)."""
    subject = load_subject(demo_pipeline["manifest"])
    res = PIPELINE.run(subject, make_cache(tmp_path / "ray-cache"), ["frames"], executor=ray_executor)
    for stage in ("body", "frames"):
        local = demo_pipeline["results"][stage]
        assert res[stage].status == "ran" and res[stage].key == local.key, stage
        assert _hashes(res[stage].artifact) == _hashes(local.artifact), stage
    assert len(_hashes(res["frames"].artifact)) >= 8  # every frame's npz is compared


# ------------------------------------------------------------------------------------ failures on a toy pipeline
@dataclass(frozen=True)
class Subj:
    id: str
    mode: str  # "ok" | "flaky" (frame 2 fails on its first try) | "bad" (frame 3 always fails) | "stage" (stage fails)
    marks: str  # a folder for attempt counters


class P(BaseModel):
    id: str
    mode: str
    marks: str


def _item(job: tuple[int, str, str]) -> dict[str, int]:
    i, mode, marks = job
    tries = Path(marks) / f"frame{i}.tries"
    with open(tries, "a") as f:
        f.write("x")
    n = len(tries.read_text())
    if (mode == "flaky" and i == 2 and n == 1) or (mode == "bad" and i == 3):
        raise RuntimeError(f"boom on frame {i}")
    return {"frame": i, "square": i * i, "pid": os.getpid()}


def _stage(ctx: StageContext) -> dict[str, Any]:
    p = ctx.params
    if p.mode == "stage":
        raise ValueError("stage body broke")
    jobs = [(i, p.mode, p.marks) for i in range(6)]
    out = ctx.map(_item, jobs, labels=[f"frame {i}" for i in range(6)])
    write_json(ctx.out_dir / "out.json", {"rows": out, "stage_pid": os.getpid()})
    return {"rows": len(out)}


class Recorder(NullReporter):
    """Per stage row: the total announced and the sum of the advances (the driver's progress bar)."""

    def __init__(self) -> None:
        self.total: dict[str, int] = {}
        self.done: dict[str, int] = {}

    def stage_total(self, stage: str, total: int) -> None:
        self.total[stage] = total

    def stage_advance(self, stage: str, n: int = 1) -> None:
        self.done[stage] = self.done.get(stage, 0) + n


def test_retry_then_one_line_failure_and_the_other_subjects_finish(ray_executor, tmp_path) -> None:
    pipe = Pipeline([Stage("m", "1", (), lambda s: P(id=s.id, mode=s.mode, marks=s.marks), _stage, ("out.json",))])
    cache = Cache(tmp_path / "cache")
    subjects = []
    for sid, mode in (("good", "ok"), ("flaky", "flaky"), ("bad", "bad"), ("broken", "stage")):
        (tmp_path / sid).mkdir()
        subjects.append(Subj(sid, mode, str(tmp_path / sid)))
    rec = Recorder()
    out = {o.subject: o for o in run_subjects(pipe, subjects, cache, ["m"], ray_executor, rec)}

    for sid in ("good", "flaky"):
        art = out[sid].results["m"].artifact
        rows = json.loads(art.file("out.json").read_text())
        assert [r["square"] for r in rows["rows"]] == [i * i for i in range(6)]
        pids = {r["pid"] for r in rows["rows"]} | {rows["stage_pid"]}
        assert os.getpid() not in pids  # the stage and its frames ran in Ray workers, not in this process
    assert (tmp_path / "flaky" / "frame2.tries").read_text() == "xx"  # failed once, retried once, then fine
    assert rec.total["good/m"] == rec.done["good/m"] == 6  # per-frame progress of a Ray stage task reaches the bar
    assert out["bad"].results is None
    assert out["bad"].error == "subject bad, stage m, frame 3: RuntimeError: boom on frame 3 (2 tries)"
    assert (tmp_path / "bad" / "frame3.tries").read_text() == "xx"
    assert out["broken"].error == "subject broken, stage m: ValueError: stage body broke (2 tries)"
    # nothing half-written of the failed subjects: no artifact, no temp folder, no ref
    assert sorted(p.name for p in (cache.root / "refs").iterdir()) == ["flaky", "good"]
    assert list((cache.root / "tmp").iterdir()) == []
    assert len(list((cache.root / "artifacts" / "m").iterdir())) == 2


# ------------------------------------------------------------------------------------------ training as a Ray task
def _boom() -> None:
    raise RuntimeError("out of memory on the node")


def test_train_as_a_ray_task_matches_a_local_run(
    ray_executor, tmp_path, tmp_path_factory, body_model, monkeypatch
) -> None:
    """`freecloth train --executor ray`: the run trains in a Ray worker, writes the same run directory, and its
    losses equal a local run's (same seed, same threads); a user error comes back as it is, a crashing task as one
    line naming subject and stage."""
    from test_freecloth_model import session_synthetic_shards
    from test_train import _Cache, _fake_dag

    from commands.train import train_command
    from model.train.checkpoints import CHECKPOINT
    from pipeline.engine.executors import TaskFailed
    from pipeline.errors import FreeclothError

    shards = session_synthetic_shards(tmp_path_factory, body_model)
    conf = tmp_path / "over.yaml"
    conf.write_text("epochs: 1\nbatch_size: 3\nlog_every: 1\n")
    kw: dict[str, Any] = {"preset": "tiny", "config": conf, "device": "cpu", "run_dag": _fake_dag(shards)}
    torch = pytest.importorskip("torch")
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)  # the Ray task's threads: its 2 CPUs
        local = train_command(subject="subj", cache=_Cache(tmp_path / "local"), **kw)
    finally:
        torch.set_num_threads(threads)
    import commands.train

    def not_here(*args: Any) -> None:
        raise AssertionError("trained in the driver, not in a Ray worker")

    monkeypatch.setattr(commands.train, "_train", not_here)  # this process only: the worker imports its own
    remote = train_command(subject="subj", cache=_Cache(tmp_path / "ray"), executor=ray_executor, cpus=2, **kw)
    run = tmp_path / "ray" / "runs" / "subj-tiny"
    assert getattr(remote, "run_dir", None) == run
    assert (run / CHECKPOINT).is_file() and (run / "metrics.jsonl").is_file()
    assert len(remote.losses) == len(local.losses) == 2
    np.testing.assert_allclose(remote.losses, local.losses, rtol=1e-5)

    with pytest.raises(FreeclothError, match="holds a trained run"):  # raised in the task, re-raised here as it is
        train_command(subject="subj", cache=_Cache(tmp_path / "ray"), executor=ray_executor, **kw)
    with pytest.raises(TaskFailed) as e:
        ray_executor.call(_boom, resources={"num_cpus": 1.0}, where="subject subj, train")
    assert str(e.value) == "subject subj, train: RuntimeError: out of memory on the node (1 try)"
