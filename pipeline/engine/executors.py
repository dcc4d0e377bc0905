"""Where stage work runs: this process plus a local fork pool (`LocalExecutor`), or Ray tasks (`RayExecutor`).

The engine (`pipeline.engine.cache`) asks an executor for two things only: ``run_stage(ctx)`` — one stage of one
subject, returning its stats — and ``map(fn, items, ...)`` — a stage's per-frame work, ordered results. Keys, locks,
manifests and the atomic rename stay in the engine's process, so the cache is the same whichever executor built it
(artifacts are hash-equal: tests/test_ray.py). With Ray the cache root must be a path every node sees (a shared
filesystem); the engine creates each temp directory, the stage task writes into it, the engine renames it into place.

Failures: a failing task is tried ``retries + 1`` times, then reported as one `TaskFailed` line naming the subject,
the stage and the frame. A `FreeclothError` (bad user input: deterministic) is never retried. Ray also retries tasks
whose worker died (OOM, a lost node).

Ray resources per task: one CPU for every stage and per-frame task (simulation, ray casting); a stage in
`GPU_STAGES` (the SAM encoder of `segment`) also asks for one GPU when the cluster has one. `freecloth train
--executor ray` runs the training as one task (`RayExecutor.call`) with `train_resources`: its CPUs, plus one GPU when
the cluster has one and the device is not "cpu"; several GPUs for one run: torchrun (`model.train.distributed`).
"""

from __future__ import annotations

import contextlib
import shutil
import socket
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

from pipeline.errors import FreeclothError

if TYPE_CHECKING:
    from pipeline.engine.cache import Reporter, StageContext

T = TypeVar("T")
R = TypeVar("R")

# stage -> does this stage's run need a GPU when the cluster has one (given its params)
GPU_STAGES: dict[str, Callable[[Any], bool]] = {"segment": lambda params: getattr(params, "backend", None) == "sam"}


class TaskFailed(FreeclothError):
    """A task failed after its retries: 'subject S, stage X, frame N: <error> (k tries)'."""


def one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[0]}" if msg else type(e).__name__


class Executor(Protocol):
    name: str

    def close(self) -> None:
        """Release what the executor started (a local Ray)."""
        ...

    def run_stage(self, ctx: StageContext) -> dict[str, Any] | None:
        """Run ``ctx.stage`` (writing into ``ctx.out_dir``); returns its stats."""
        ...

    def map(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        initializer: Callable[..., None] | None = None,
        initargs: tuple[Any, ...] = (),
        *,
        labels: Sequence[str] | None = None,
        where: str = "",
        advance: Callable[[], None] | None = None,
    ) -> list[R]:
        """[fn(item) for item in items], in order. `initializer(*initargs)` runs once in each process before its
        first item (per-process state, e.g. a body model). `labels` name items in errors ('frame 3'), `where` names
        the subject and stage; `advance` is called once per finished item."""
        ...


def _label(labels: Sequence[str] | None, i: int) -> str:
    return labels[i] if labels is not None else f"item {i}"


def _failed(where: str, label: str, err: str, tries: int) -> TaskFailed:
    """'subject S, stage X[, frame N]: <error> (k tries)'; no `label` for a whole stage or job."""
    head = f"{where}, {label}" if label else where
    return TaskFailed(f"{head}: {err} ({tries} {'try' if tries == 1 else 'tries'})")


# ---------------------------------------------------------------------------------------------------- local pool
@dataclass
class LocalExecutor:
    """Stages in this process; per-frame work in a fork pool of `workers` processes (serial when 1)."""

    workers: int = 1
    retries: int = 1
    name: str = "local"

    def run_stage(self, ctx: StageContext) -> dict[str, Any] | None:
        return ctx.stage.resolve()(ctx)

    def close(self) -> None:
        pass

    def map(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        initializer: Callable[..., None] | None = None,
        initargs: tuple[Any, ...] = (),
        *,
        labels: Sequence[str] | None = None,
        where: str = "",
        advance: Callable[[], None] | None = None,
    ) -> list[R]:
        tick = advance or (lambda: None)
        if self.workers <= 1 or len(items) <= 1:
            if initializer is not None:
                initializer(*initargs)
            out = []
            for i, it in enumerate(items):
                out.append(self._serial_call(fn, it, where, _label(labels, i)))
                tick()
            return out
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # fork keeps start-up cheap (no re-import of torch/anny per worker, initargs are inherited, not pickled)
        ctx = mp.get_context("fork")
        results: list[Any] = [None] * len(items)
        init = (_worker_init, (initializer, initargs))
        with ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=init[0], initargs=init[1]) as ex:
            futs = {ex.submit(fn, it): (i, 1) for i, it in enumerate(items)}
            with _stop_on_interrupt(ex):
                self._collect(ex, fn, items, futs, results, labels, where, tick)
        return results

    def _collect(
        self,
        ex: Any,
        fn: Callable[[T], R],
        items: Sequence[T],
        futs: dict[Any, tuple[int, int]],
        results: list[Any],
        labels: Sequence[str] | None,
        where: str,
        tick: Callable[[], None],
    ) -> None:
        from concurrent.futures import as_completed
        from concurrent.futures.process import BrokenProcessPool

        while futs:
            f = next(as_completed(futs))
            i, tries = futs.pop(f)
            try:
                results[i] = f.result()
            except FreeclothError:
                raise
            except BrokenProcessPool as e:  # a worker died (killed, OOM): the pool is gone, no retry here
                raise _failed(where, _label(labels, i), f"worker process died ({one_line(e)})", tries) from e
            except Exception as e:
                if tries > self.retries:
                    for g in futs:
                        g.cancel()
                    raise _failed(where, _label(labels, i), one_line(e), tries) from e
                futs[ex.submit(fn, items[i])] = (i, tries + 1)
                continue
            tick()

    def _serial_call(self, fn: Callable[[T], R], item: T, where: str, label: str) -> R:
        for tries in range(1, self.retries + 2):
            try:
                return fn(item)
            except FreeclothError:
                raise
            except Exception as e:
                if tries > self.retries:
                    raise _failed(where, label, one_line(e), tries) from e
        raise AssertionError("unreachable")


# ------------------------------------------------------------------------------------------------------------ ray
def _worker_init(initializer: Callable[..., None] | None, initargs: tuple[Any, ...]) -> None:
    """A pool worker leaves Ctrl-C to the parent (which stops the pool: no traceback per worker) and dies quietly on
    SIGTERM."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if initializer is not None:
        initializer(*initargs)


@contextlib.contextmanager
def _stop_on_interrupt(ex: Any) -> Iterator[None]:
    """On Ctrl-C / SIGTERM in the parent: cancel what has not started and end the workers now (their items are
    per-frame work of an unfinished stage, whose temp folder is removed), instead of waiting for them."""
    try:
        yield
    except KeyboardInterrupt:
        ex.shutdown(wait=False, cancel_futures=True)
        for p in list(getattr(ex, "_processes", {}).values()):  # no public API ends a running worker
            p.terminate()
        raise


class _UserError:
    """A FreeclothError raised in a task, returned as a value so Ray does not retry it."""

    def __init__(self, error: FreeclothError) -> None:
        self.error = error


_INIT: dict[str, str] = {}  # per Ray worker process: token of the map whose initializer ran here last


def _ray_item(token: str, init: list[Any] | None, fn: Callable[[Any], Any], item: Any) -> Any:
    """One per-frame task. `init` = [ObjectRef of (initializer, initargs)], nested so Ray does not fetch it for
    every task: it is fetched and run only when this worker has not yet run this map's initializer."""
    import ray

    try:
        if init is not None and _INIT.get("token") != token:
            initializer, initargs = ray.get(init[0])
            initializer(*initargs)
            _INIT["token"] = token
        return fn(item)
    except FreeclothError as e:
        return _UserError(e)


def _ray_call(fn: Callable[..., Any], args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
    """One whole job as a task (`RayExecutor.call`)."""
    try:
        return fn(*args, **kwargs)
    except FreeclothError as e:
        return _UserError(e)


def _ray_stage(ctx: StageContext) -> Any:
    """One stage task. Every attempt starts from an empty output directory (a retry never sees a failed attempt's
    files)."""
    shutil.rmtree(ctx.out_dir, ignore_errors=True)
    ctx.out_dir.mkdir(parents=True)
    try:
        return ctx.stage.resolve()(ctx)
    except FreeclothError as e:
        return _UserError(e)


class _Progress:
    """A Ray actor (no CPU) holding per-stage progress: [total, done] and the latest status line by key. The stage
    task reports into it; the driver polls it for the progress bar."""

    def __init__(self) -> None:
        self.state: dict[str, list[int]] = {}
        self.text: dict[str, str] = {}

    def total(self, key: str, n: int) -> None:
        self.state[key] = [n, 0]

    def advance(self, key: str, n: int) -> None:
        self.state.setdefault(key, [0, 0])[1] += n

    def status(self, key: str, text: str) -> None:
        self.text[key] = text

    def take(self, key: str, final: bool = False) -> tuple[int, int, str]:
        t, d = self.state.pop(key, [0, 0]) if final else self.state.get(key, [0, 0])
        text = self.text.pop(key, "") if final else self.text.get(key, "")
        return t, d, text


class _RemoteReporter:
    """The reporter a Ray stage task gets: per-frame progress goes to the `_Progress` actor (fire and forget)."""

    def __init__(self, actor: Any, key: str) -> None:
        self.actor, self.key = actor, key

    def stage_start(self, stage: str, key: str, cached: bool) -> None:
        pass

    def stage_total(self, stage: str, total: int) -> None:
        self.actor.total.remote(self.key, total)

    def stage_advance(self, stage: str, n: int = 1) -> None:
        self.actor.advance.remote(self.key, n)

    def stage_status(self, stage: str, text: str) -> None:
        self.actor.status.remote(self.key, text)

    def stage_done(self, stage: str, key: str, status: str, seconds: float) -> None:
        pass


class _Forward:
    """Called by the driver while it waits for a stage task: moves the actor's progress to the real reporter."""

    def __init__(self, actor: Any, key: str, reporter: Reporter, stage: str) -> None:
        self.actor, self.key, self.reporter, self.stage = actor, key, reporter, stage
        self.total, self.done, self.text = 0, 0, ""

    def __call__(self, final: bool = False) -> None:
        import ray

        total, done, text = ray.get(self.actor.take.remote(self.key, final))
        if text and text != self.text:
            self.reporter.stage_status(self.stage, text)
            self.text = text
        if total and total != self.total:
            self.reporter.stage_total(self.stage, total)
            self.total, self.done = total, 0
        if done > self.done:
            self.reporter.stage_advance(self.stage, done - self.done)
            self.done = done


_REMOTE: dict[str, Any] = {}


def _remote(name: str) -> Any:
    import ray

    if name not in _REMOTE:
        _REMOTE[name] = ray.remote({"item": _ray_item, "stage": _ray_stage, "call": _ray_call}[name])
    return _REMOTE[name]


def _check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """A `host:port` (or `ray://host:port`) address must accept a TCP connection within `timeout_s`: Ray itself
    retries an unreachable one for minutes with log lines, not one error."""
    if not address or address in ("auto", "local"):
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return  # not host:port; Ray reports it
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise FreeclothError(f"--ray-address {address}: cannot connect ({e.strerror or type(e).__name__})") from None


@dataclass
class RayExecutor:
    """Stages and per-frame work as Ray tasks. `address`: a running cluster ('auto', 'ray://host:10001', ...) or
    None to start a local Ray with `num_cpus` CPUs (default: all). The executor is picklable: a stage task uses it
    for its own per-frame tasks (nested tasks; a task blocked on them gives its CPU back to Ray)."""

    address: str | None = None
    num_cpus: int | None = None
    retries: int = 2
    object_store_mb: int | None = None  # local Ray only; None: Ray's default
    name: str = "ray"
    _started_here: bool = field(default=False, repr=False, compare=False)
    _gpus: float | None = field(default=None, repr=False, compare=False)
    _actor: Any = field(default=None, repr=False, compare=False)  # the _Progress actor (driver only)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_started_here": False, "_actor": None}

    def start(self) -> RayExecutor:
        """Connect to (or start) Ray once; idempotent, and a no-op inside a Ray worker."""
        try:
            import ray
        except ImportError:
            raise FreeclothError("--executor ray: Ray is not installed (pip install 'freecloth[ray]')") from None
        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            if self.address is None:
                kw["num_cpus"] = self.num_cpus
                # Ray runs its workers at niceness 15 by default: on a busy machine a local Ray's tasks (and a
                # training task: 4x slower beside one other job, measured) would yield to everything else
                kw["_system_config"] = {"worker_niceness": 0}
                if self.object_store_mb:
                    kw["object_store_memory"] = self.object_store_mb * 1024 * 1024
            _check_reachable(self.address)
            try:
                ray.init(address=self.address or "local", **kw)  # "local": never attach to someone's cluster
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise FreeclothError(f"--ray-address {self.address}: cannot connect ({one_line(e)})") from None
            self._started_here = True
        if self._gpus is None:
            self._gpus = float(ray.cluster_resources().get("GPU", 0.0))
        return self

    def subject_slots(self) -> int:
        """How many subjects to drive at once: the cluster's CPUs (a blocked stage task gives its CPU back, so more
        subjects in flight would only hold more worker processes in memory). A local Ray is not started for this:
        a fully cached run never starts it."""
        import os

        import ray

        if self.address is None and not ray.is_initialized():
            return max(1, self.num_cpus or os.cpu_count() or 1)
        self.start()
        return max(1, int(ray.cluster_resources().get("CPU", 1)))

    def close(self) -> None:
        """Shut Ray down if this executor started it."""
        if self._started_here:
            import ray

            ray.shutdown()
            self._started_here = False
        self._actor = None

    def __enter__(self) -> RayExecutor:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def resources(self, stage: str, params: Any) -> dict[str, float]:
        """Ray resources of one stage task: 1 CPU, plus 1 GPU for a GPU stage when the cluster has one."""
        res = {"num_cpus": 1.0}
        if self._gpus and stage in GPU_STAGES and GPU_STAGES[stage](params):
            res["num_gpus"] = 1.0
        return res

    def train_resources(self, device: str, cpus: int) -> dict[str, float]:
        """Ray resources of a training task: `cpus` CPUs (Ray sets the task's thread count from them), plus one GPU
        when the cluster has one and `device` is not "cpu"."""
        if self._gpus is None:
            self.start()
        res = {"num_cpus": float(max(1, cpus))}
        if self._gpus and device != "cpu":
            res["num_gpus"] = 1.0
        return res

    def call(
        self,
        fn: Callable[..., R],
        *args: Any,
        resources: dict[str, float],
        where: str,
        poll: Callable[[], None] | None = None,
        **kwargs: Any,
    ) -> R:
        """fn(*args, **kwargs) as one Ray task with `resources`; `poll` runs every 0.5 s while it does. Not retried
        (a training run resumes from its checkpoint instead); a failure is one `TaskFailed` line naming `where`."""
        self.start()
        task = _remote("call").options(**resources, max_retries=0, retry_exceptions=False)
        ref = task.remote(fn, args, kwargs)
        (value,) = self._gather([ref], None, where, None, stage_level=True, poll=poll, tries=1)
        return value

    def run_stage(self, ctx: StageContext) -> dict[str, Any] | None:
        import ray

        self.start()
        if self._actor is None:  # one per driver; made here, not in start(), so a cached run never makes it
            self._actor = ray.remote(num_cpus=0)(_Progress).remote()
        key = uuid.uuid4().hex
        remote_ctx = replace(ctx, reporter=_RemoteReporter(self._actor, key), executor=self)
        task = _remote("stage").options(
            **self.resources(ctx.stage.name, ctx.params), max_retries=self.retries, retry_exceptions=True
        )
        where = f"subject {getattr(ctx.subject, 'id', '?')}, stage {ctx.stage.name}"
        forward = _Forward(self._actor, key, ctx.reporter, ctx.stage.name)
        (value,) = self._gather([task.remote(remote_ctx)], None, where, None, stage_level=True, poll=forward)
        forward(final=True)
        return value

    def map(
        self,
        fn: Callable[[T], R],
        items: Sequence[T],
        initializer: Callable[..., None] | None = None,
        initargs: tuple[Any, ...] = (),
        *,
        labels: Sequence[str] | None = None,
        where: str = "",
        advance: Callable[[], None] | None = None,
    ) -> list[R]:
        import ray

        self.start()
        if not items:
            return []
        token = uuid.uuid4().hex
        init = [ray.put((initializer, initargs))] if initializer is not None else None
        task = _remote("item").options(num_cpus=1, max_retries=self.retries, retry_exceptions=True)
        refs = [task.remote(token, init, fn, it) for it in items]
        return self._gather(refs, labels, where, advance)

    def _gather(
        self,
        refs: list[Any],
        labels: Sequence[str] | None,
        where: str,
        advance: Callable[[], None] | None,
        stage_level: bool = False,
        poll: Callable[[], None] | None = None,
        tries: int | None = None,
    ) -> list[Any]:
        """Results of `refs` in order; the first failure cancels the rest and raises one `TaskFailed` line (saying
        `tries`, default retries + 1)."""
        import ray
        from ray.exceptions import RayError, RayTaskError

        n_tries = self.retries + 1 if tries is None else tries
        index = {r: i for i, r in enumerate(refs)}
        out: list[Any] = [None] * len(refs)
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=min(len(pending), 64), timeout=0.5)
                if poll is not None:
                    poll()
                for r in done:
                    i = index[r]
                    label = "" if stage_level else _label(labels, i)
                    try:
                        value = ray.get(r)
                    except RayTaskError as e:
                        cause = e.cause if getattr(e, "cause", None) is not None else e
                        if isinstance(cause, TaskFailed):  # a stage task whose per-frame task failed: already named
                            raise TaskFailed(str(cause)) from None
                        raise _failed(where, label, one_line(cause), n_tries) from None
                    except RayError as e:  # the worker died, a node was lost, ...
                        raise _failed(where, label, f"{type(e).__name__} (worker lost)", n_tries) from None
                    if isinstance(value, _UserError):
                        raise value.error
                    out[i] = value
                    if advance is not None:
                        advance()
        except BaseException:
            for r in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(r, recursive=True)
            raise
        return out


def make_executor(
    name: str, workers: int = 2, ray_address: str | None = None, retries: int | None = None
) -> LocalExecutor | RayExecutor:
    """`--executor local|ray`: a fork pool of `workers`, or Ray (a cluster at `ray_address`, else a local Ray
    with `workers` CPUs)."""
    if name == "local":
        if ray_address is not None:
            raise FreeclothError("--ray-address needs --executor ray")
        return LocalExecutor(workers) if retries is None else LocalExecutor(workers, retries)
    if name == "ray":
        ex = RayExecutor(address=ray_address, num_cpus=None if ray_address else workers)
        if retries is not None:
            ex.retries = retries
        return ex
    raise FreeclothError(f"--executor: unknown executor '{name}' (local, ray)")
