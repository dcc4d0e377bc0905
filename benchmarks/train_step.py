"""Training-step benchmark: what `freecloth train` does per step, timed by calling the training loop's own functions
(printed, never asserted).

For each preset it builds a run exactly as `freecloth train` does (`model.train.loop._setup` on a demo subject's
``shards`` artifact: real anny sizes, the preset's model and N_g, the train split's DataLoader with the loop's batch
sampler) and runs `model.train.loop._train_step` on successive batches: skinning from bones on the device
(`skin_vertices`), host<->device copies, the BodySDF refit (`set_vertices`) on the posed body, forward, losses (with the
collision term's SDF query), backward, gradient clip and the Adam step. Data (shard read + collate, `num_workers` 0 as
the default config) is timed separately.

First the real step is timed as it is (no instrumentation): first step (BodySDF build included), then the median of
`--steps` steps. Then `--steps` more steps with the functions `_train_step` calls wrapped by timers (forward and losses
also broken into their main pieces, indented), for the breakdown; "other" = step time minus the timed parts: the
host<->device copies, flips / condition-set draws, zero_grad and bookkeeping.

The default batch is 2, not the official config's 8: on a 2-core CPU one official step at batch 8 takes minutes and
far more memory (`--batch 0` runs each preset's own batch; the peak resident memory is printed). Wall times on a
shared machine depend on its load (printed); the CPU seconds of a step depend much less on it.

Run: .venv/bin/python benchmarks/train_step.py [--subject demo-skirt] [--presets official tiny] [--batch 2]
     [--steps 2] [--generated-points garment|N] [--deform-only] [--device cpu|cuda] [--threads N]
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.train import loop
from model.train.config import TrainConfig
from model.train.schedule import epoch_batches, epoch_order
from pipeline.body.sdf import BodySDF
from pipeline.dag import PIPELINE
from pipeline.engine.cache import Cache
from pipeline.subject import find_subject


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


class Timers:
    """Seconds per named part, accumulated by wrapped callables (synchronised on CUDA so each part owns its time)."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.seconds: dict[str, float] = {}

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            sync(self.device)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                sync(self.device)
                self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0

        return timed


# (name, indented under the previous top-level part?) in print order
PARTS = (
    ("skinning (skin_vertices)", False),
    ("SDF refit (BodySDF.set_vertices)", False),
    ("forward", False),
    ("local encoder (PointNet++)", True),
    ("pose decoder", True),
    ("generator condition", True),
    ("part encoder + folding generator", True),
    ("losses (compute_losses)", False),
    ("collision SDF query (BodySDF)", True),
    ("backward", False),
    ("gradient clip", False),
    ("optimizer step (Adam)", False),
)


@contextmanager
def instrumented(run: Any, timers: Timers) -> Iterator[None]:
    """Wrap the functions `_train_step` calls (module attributes, class methods, instance methods) by timers."""
    model = run.model
    patches: list[tuple[Any, str, Callable[..., Any]]] = [
        (loop, "skin_vertices", loop.skin_vertices),
        (BodySDF, "set_vertices", BodySDF.set_vertices),
        (BodySDF, "forward", BodySDF.forward),
        (loop, "compute_losses", loop.compute_losses),
        (torch.Tensor, "backward", torch.Tensor.backward),
        (torch.nn.utils, "clip_grad_norm_", torch.nn.utils.clip_grad_norm_),
    ]
    names = dict(
        zip(
            [id(p[2]) for p in patches],
            [
                "skinning (skin_vertices)",
                "SDF refit (BodySDF.set_vertices)",
                "collision SDF query (BodySDF)",
                "losses (compute_losses)",
                "backward",
                "gradient clip",
            ],
            strict=True,
        )
    )
    instance = [
        (model, "forward", "forward"),
        (model.local_encoder, "forward", "local encoder (PointNet++)"),
        (model.decoder, "forward", "pose decoder"),
        (run.optimizer, "step", "optimizer step (Adam)"),
    ]
    if model.generator is not None:
        instance += [
            (model, "condition", "generator condition"),
            (model, "generate", "part encoder + folding generator"),
        ]
    with ExitStack() as stack:
        for owner, attr, fn in patches:
            setattr(owner, attr, timers.wrap(names[id(fn)], fn))
            stack.callback(setattr, owner, attr, fn)
        for obj, attr, name in instance:
            own = obj.__dict__.get(attr)  # an instance attribute already there, else the class's method
            setattr(obj, attr, timers.wrap(name, getattr(obj, attr)))
            stack.callback(setattr, obj, attr, own) if own is not None else stack.callback(delattr, obj, attr)
        yield


def batches(run: Any) -> Iterator[dict[str, torch.Tensor]]:
    """The loop's DataLoader (its sampler and collate, `num_workers` of the config), epoch after epoch."""
    cfg = run.cfg
    dl, sampler = loop.data_loader(run)
    epoch = 0
    while True:
        sampler.set(epoch_batches(epoch_order(run.n_frames, cfg.seed, epoch), cfg.batch_size, run.min_batch))
        yield from dl
        epoch += 1


def timed_steps(
    run: Any, data: Iterator[dict[str, Any]], n: int, step0: int
) -> tuple[list[float], list[float], list[float]]:
    """(data seconds, step seconds, step CPU seconds of this process) of `n` calls of the loop's `_train_step`."""
    t_data, t_step, c_step = [], [], []
    for i in range(n):
        t0 = time.perf_counter()
        batch = next(data)
        t1, c1 = time.perf_counter(), time.process_time()
        loop._train_step(run, batch, step0 + i, 0)
        sync(run.device)
        t_data.append(t1 - t0)
        t_step.append(time.perf_counter() - t1)
        c_step.append(time.process_time() - c1)
    return t_data, t_step, c_step


def bench_preset(preset: str, shards: Path, subject: str, args: argparse.Namespace) -> None:
    over: dict[str, Any] = {"device": args.device, "checkpoint_every": 0, "num_workers": args.workers}
    if args.batch:
        over["batch_size"] = args.batch
    if args.generated_points:
        over["generated_points"] = int(args.generated_points) if args.generated_points.isdigit() else "garment"
    if args.deform_only:
        over["deform_only"] = True
    cfg = TrainConfig.from_preset(preset).with_overrides(over, "benchmark")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run, _ = loop._setup(cfg, shards, Path(tmp) / "run", False, subject)
        t_setup = time.perf_counter() - t0
        run.model.train()
        counts, branches = run.model.parameter_counts(), run.model.branch_counts()
        b = cfg.batch_size
        print(
            f"\n{preset}: batch {b}, {counts['networks'] / 1e6:.2f} M network parameters, output points {branches}, "
            f"amp {run.use_amp}, skinning on the device: {run.skin is not None}; set-up {t_setup:.1f} s"
        )
        data = batches(run)
        _, s0, _ = timed_steps(run, data, 1, 0)
        t_data, t_step, c_step = timed_steps(run, data, args.steps, 1)
        step, data_s = float(np.median(t_step)), float(np.median(t_data))
        print(
            f"  real step: first {s0[0]:.2f} s (builds BodySDF); then median {step:.3f} s wall (min {min(t_step):.3f}),"
            f" {float(np.median(c_step)):.3f} s CPU (all threads) over {args.steps}; data (read + collate) median "
            f"{data_s * 1e3:.1f} ms -> {b / (step + data_s):.2f} frames/s"
        )
        timers = Timers(run.device)
        with instrumented(run, timers):
            _, t_wrapped, _ = timed_steps(run, data, args.steps, 1 + args.steps)
        per = {k: v / args.steps for k, v in timers.seconds.items()}
        wall = float(np.mean(t_wrapped))
        top = sum(per.get(name, 0.0) for name, nested in PARTS if not nested)
        print(f"  breakdown, mean of {args.steps} instrumented steps ({wall:.3f} s each):")
        for name, nested in PARTS:
            if name in per:
                pad = "      " if nested else "    "
                print(f"{pad}{name:34s} {per[name] * 1e3:9.1f} ms  {100 * per[name] / wall:5.1f} %")
        other = wall - top
        print(f"    {'other (copies, draws, zero_grad, ...)':34s} {other * 1e3:9.1f} ms  {100 * other / wall:5.1f} %")
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # kB on Linux
        print(f"  peak resident memory of this process so far: {peak:.1f} GB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subject", default="demo-skirt")
    ap.add_argument("--presets", nargs="+", default=["official", "tiny"])
    ap.add_argument("--batch", type=int, default=2, help="batch size; 0: the preset's (official: 8, see above)")
    ap.add_argument("--steps", type=int, default=2, help="steps timed plain, then as many instrumented")
    ap.add_argument("--workers", type=int, default=0, help="DataLoader workers (the default config's: 0)")
    ap.add_argument("--generated-points", default=None, help="N_g: 'garment' (32,768 long dress, else 16,384) or N")
    ap.add_argument("--deform-only", action="store_true", help="the ablation without the generator")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--cache-dir", default=os.environ.get("FREECLOTH_CACHE", "~/.cache/freecloth"))
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    res = PIPELINE.run(find_subject(args.subject), Cache(Path(args.cache_dir).expanduser()), ["shards"], workers=2)
    shards = res["shards"].artifact.path
    load = os.getloadavg()
    print(
        f"subject {args.subject}, shards {shards}; torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"device {args.device}; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores"
    )
    for preset in args.presets:
        bench_preset(preset, shards, args.subject, args)


if __name__ == "__main__":
    main()
