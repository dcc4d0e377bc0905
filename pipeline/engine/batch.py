"""The DAG over many subjects (`freecloth preprocess all`): one failing subject is reported in one line (naming its
stage, and its frame when a per-frame task failed) and the others finish. Local executor: subjects one after another;
Ray: several at once, each driven by a thread of this process that submits its stage tasks."""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pipeline.engine.executors import Executor, TaskFailed, one_line
from pipeline.errors import FreeclothError

if TYPE_CHECKING:
    from pipeline.engine.cache import Cache, Pipeline, Reporter, StageResult


class SubjectReporter:
    """A reporter of one subject among several: prefixes stage rows with the subject id and remembers the stage
    running now (so a failure can name it)."""

    def __init__(self, inner: Reporter, subject: str) -> None:
        self.inner, self.subject, self.running = inner, subject, ""

    def _n(self, stage: str) -> str:
        return f"{self.subject}/{stage}"

    def stage_start(self, stage: str, key: str, cached: bool) -> None:
        self.running = stage
        self.inner.stage_start(self._n(stage), key, cached)

    def stage_total(self, stage: str, total: int) -> None:
        self.inner.stage_total(self._n(stage), total)

    def stage_advance(self, stage: str, n: int = 1) -> None:
        self.inner.stage_advance(self._n(stage), n)

    def stage_done(self, stage: str, key: str, status: str, seconds: float) -> None:
        self.running = ""
        self.inner.stage_done(self._n(stage), key, status, seconds)


@dataclass
class SubjectOutcome:
    subject: str
    results: dict[str, StageResult] | None  # None: failed
    error: str | None = None
    seconds: float = 0.0


def run_subjects(
    pipeline: Pipeline,
    subjects: Iterable[Any],
    cache: Cache,
    targets: Sequence[str],
    executor: Executor,
    reporter: Reporter,
    force: Sequence[str] = (),
    parallel: int | None = None,
) -> list[SubjectOutcome]:
    """Build `targets` for every subject; one failing subject is reported (one line) and the others finish.

    Local executor: subjects one after another (each with its fork pool). Ray: up to `parallel` subjects at once
    (default: the cluster's CPUs), each driven by a thread of this process that submits its stage tasks; Ray's
    scheduler shares the cluster between them."""
    subs = list(subjects)
    slots = getattr(executor, "subject_slots", None)
    n = min(len(subs), parallel or (slots() if slots is not None else 1))

    def one(s: Any) -> SubjectOutcome:
        rep = SubjectReporter(reporter, s.id)
        t0 = time.perf_counter()
        try:
            res = pipeline.run(s, cache, targets, force=force, reporter=rep, executor=executor)
        except TaskFailed as e:
            return SubjectOutcome(s.id, None, str(e), time.perf_counter() - t0)
        except Exception as e:  # the other subjects go on; --debug users rerun `preprocess subject` for a trace
            stage = f", stage {rep.running}" if rep.running else ""
            msg = str(e) if isinstance(e, FreeclothError) else one_line(e)
            return SubjectOutcome(s.id, None, f"subject {s.id}{stage}: {msg}", time.perf_counter() - t0)
        return SubjectOutcome(s.id, res, None, time.perf_counter() - t0)

    if n <= 1:
        return [one(s) for s in subs]
    with ThreadPoolExecutor(n, thread_name_prefix="subject") as pool:
        return list(pool.map(one, subs))
