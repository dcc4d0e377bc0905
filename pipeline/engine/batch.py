"""The DAG over many subjects (`freecloth preprocess all`): one failing subject is reported in one line (naming its
stage, and its frame when a per-frame task failed) and the others finish.

Local executor of W workers: with several subjects, up to W subjects at once, each in a forked process that runs its
whole DAG serially (one job per core: a subject's per-subject stages, e.g. a cloth simulation or the body build, are
single-threaded, so a fork pool per frame leaves cores idle through them); with one subject, its per-frame work in a
fork pool. Ray: several subjects at once, each driven by a thread of this process that submits its stage tasks."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pipeline.engine.executors import Executor, LocalExecutor, TaskFailed, one_line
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

    def stage_status(self, stage: str, text: str) -> None:
        self.inner.stage_status(self._n(stage), text)

    def stage_done(self, stage: str, key: str, status: str, seconds: float) -> None:
        self.running = ""
        self.inner.stage_done(self._n(stage), key, status, seconds)


class _QueueReporter:
    """The reporter of a subject run in a forked process: every event goes to the parent through a queue."""

    def __init__(self, queue: Any) -> None:
        self.queue = queue

    def stage_start(self, stage: str, key: str, cached: bool) -> None:
        self.queue.put(("stage_start", (stage, key, cached)))

    def stage_total(self, stage: str, total: int) -> None:
        self.queue.put(("stage_total", (stage, total)))

    def stage_advance(self, stage: str, n: int = 1) -> None:
        self.queue.put(("stage_advance", (stage, n)))

    def stage_status(self, stage: str, text: str) -> None:
        self.queue.put(("stage_status", (stage, text)))

    def stage_done(self, stage: str, key: str, status: str, seconds: float) -> None:
        self.queue.put(("stage_done", (stage, key, status, seconds)))


_CHILD: dict[str, Any] = {}  # per forked subject process: the parent's event queue


def _child_init(queue: Any) -> None:
    _CHILD["queue"] = queue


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

    Local executor of W workers: min(W, subjects) forked subject processes, each serial inside (`parallel=1`: one
    subject after another, each with its per-frame fork pool). Ray: up to `parallel` subjects at once (default: the
    cluster's CPUs), each driven by a thread of this process that submits its stage tasks; Ray's scheduler shares the
    cluster between them."""
    subs = list(subjects)
    local_procs = min(len(subs), executor.workers) if isinstance(executor, LocalExecutor) else 1
    if local_procs > 1 and parallel != 1:
        return _local_subjects(pipeline, subs, cache, targets, executor, reporter, force, parallel or local_procs)
    slots = getattr(executor, "subject_slots", None)
    n = min(len(subs), parallel or (slots() if slots is not None else 1))

    def drive(s: Any) -> SubjectOutcome:
        return _one(pipeline, s, cache, targets, executor, SubjectReporter(reporter, s.id), force)

    if n <= 1:
        return [drive(s) for s in subs]
    with ThreadPoolExecutor(n, thread_name_prefix="subject") as pool:
        return list(pool.map(drive, subs))


def _one(
    pipeline: Pipeline,
    s: Any,
    cache: Cache,
    targets: Sequence[str],
    executor: Executor,
    rep: SubjectReporter,
    force: Sequence[str],
) -> SubjectOutcome:
    """One subject's DAG; any failure becomes the outcome's one-line error."""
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


def _child_subject(i: int) -> SubjectOutcome:
    """In a forked process: subject i's whole DAG on a serial executor, events through the queue. The job (pipeline,
    subjects, cache, ...) is inherited through the fork, not pickled."""
    pipeline, subs, cache, targets, retries, force = _CHILD["job"]
    rep = SubjectReporter(_QueueReporter(_CHILD["queue"]), subs[i].id)
    return _one(pipeline, subs[i], cache, targets, LocalExecutor(1, retries), rep, force)


def _local_subjects(
    pipeline: Pipeline,
    subs: list[Any],
    cache: Cache,
    targets: Sequence[str],
    executor: LocalExecutor,
    reporter: Reporter,
    force: Sequence[str],
    procs: int,
) -> list[SubjectOutcome]:
    """Up to `procs` subjects at once, each in a forked process (its DAG serial inside); a thread here forwards
    their progress events to `reporter`. A process that dies (kill, OOM) fails its subject only."""
    import multiprocessing as mp
    from concurrent.futures.process import BrokenProcessPool

    ctx = mp.get_context("fork")  # no re-import of torch / the body model per subject
    queue = ctx.Queue()

    def forward() -> None:
        while (event := queue.get()) is not None:
            getattr(reporter, event[0])(*event[1])

    pump = threading.Thread(target=forward, name="subject-events", daemon=True)
    pump.start()
    outcomes: list[SubjectOutcome] = []
    try:
        _CHILD["job"] = (pipeline, subs, cache, targets, executor.retries, force)  # read by the forked children
        with ProcessPoolExecutor(procs, mp_context=ctx, initializer=_child_init, initargs=(queue,)) as pool:
            futs = [pool.submit(_child_subject, i) for i in range(len(subs))]
            for s, f in zip(subs, futs, strict=True):
                try:
                    outcomes.append(f.result())
                except BrokenProcessPool as e:
                    outcomes.append(SubjectOutcome(s.id, None, f"subject {s.id}: worker process died ({one_line(e)})"))
                except Exception as e:  # e.g. an unpicklable result
                    outcomes.append(SubjectOutcome(s.id, None, f"subject {s.id}: {one_line(e)}"))
    finally:
        _CHILD.pop("job", None)
        queue.put(None)
        pump.join()
    return outcomes
