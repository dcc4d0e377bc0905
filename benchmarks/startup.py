"""Start-up cost of the CLI: a warm ``freecloth -q preprocess subject SUBJECT`` (every artifact cached) and
``freecloth --help``, wall and CPU seconds (user + sys of the child), median of --runs; then the heavy modules each
imports (``python -X importtime``, cumulative).

    .venv/bin/python benchmarks/startup.py [--subject demo-skirt] [--cache-dir DIR] [--runs 5]

The preprocess run is run once first (cold: it builds what is missing; that run is not timed). Goals (issue 23, an
idle 2-core machine): warm run <= 0.4 s wall, --help <= 0.2 s. Beside other work the wall times are inflated; the CPU
seconds are the steadier figure. A first row times the bare interpreter (``python -c pass``: the floor under both);
each row names the HEAVY packages it imports and its heaviest outermost imports (``-X importtime``, cumulative ms of
one run).
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Modules whose import alone costs a visible share of a warm run; any of them on the warm path is a regression.
HEAVY = ("numpy", "scipy", "cv2", "torch", "trimesh", "pyarrow", "anny", "warp", "rich", "yaml", "pydantic", "typer")
HEAVY_HELP = ("markdown_it", "pygments")  # what typer's rich help formatter pulls in (cli.py's HelpGroup avoids it)


def timed(cmd: list[str], env: dict[str, str]) -> tuple[float, float]:
    """Run cmd; (wall s, its user + sys CPU s). A failing command stops the benchmark (its figures mean nothing)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)  # the child's own rusage, not that of everything run before
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)}: exit {proc.returncode}")
    return wall, usage.ru_utime + usage.ru_stime


def import_times(cmd: list[str], env: dict[str, str]) -> list[tuple[int, str, float]]:
    """(depth, module, cumulative import ms) of every import of cmd, in ``-X importtime``'s order (a module after what
    it imports, one indent deeper; depth 0: imported by the command itself)."""
    out = subprocess.run([sys.executable, "-X", "importtime", *cmd[1:]], cwd=ROOT, env=env, capture_output=True)
    rows = []
    for line in out.stderr.decode().splitlines():
        m = re.match(r"import time:\s+\d+ \|\s+(\d+) \| ( *)(\S+)", line)
        if m:
            rows.append((len(m.group(2)) // 2, m.group(3), int(m.group(1)) / 1000))
    return rows


def heavy_imports(rows: list[tuple[int, str, float]]) -> list[tuple[str, float]]:
    """(package, import ms) of the HEAVY packages among rows, largest first: the cumulative times of each package's
    outermost imports."""
    found: dict[str, float] = {}
    enclosing: list[tuple[int, str]] = []  # the imports that contain the current one, walking backwards
    for depth, module, ms in reversed(rows):
        pkg = module.split(".")[0]
        while enclosing and enclosing[-1][0] >= depth:
            enclosing.pop()
        if pkg in HEAVY + HEAVY_HELP and all(p != pkg for _, p in enclosing):
            found[pkg] = found.get(pkg, 0.0) + ms
        enclosing.append((depth, pkg))
    return sorted(found.items(), key=lambda kv: -kv[1])


def top_imports(rows: list[tuple[int, str, float]], n: int = 5) -> list[tuple[str, float]]:
    """The n heaviest imports made at depth 0 or 1 (the command's own and what they import first), cumulative ms."""
    return sorted(((m, ms) for d, m, ms in rows if d <= 1), key=lambda kv: -kv[1])[:n]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subject", default="demo-skirt")
    ap.add_argument("--cache-dir", default=None, help="artifact cache (default: the CLI's: $FREECLOTH_CACHE, ...)")
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    cache = ["--cache-dir", args.cache_dir] if args.cache_dir else []
    commands = {
        "python -c pass": [sys.executable, "-c", "pass"],
        "warm preprocess": [sys.executable, "-m", "cli", "-q", *cache, "preprocess", "subject", args.subject],
        "--help": [sys.executable, "-m", "cli", "--help"],
    }
    subprocess.run(commands["warm preprocess"], cwd=ROOT, env=env, check=True, stdout=subprocess.DEVNULL)  # cold
    for name, cmd in commands.items():
        walls, cpus = zip(*(timed(cmd, env) for _ in range(args.runs)), strict=True)
        rows = import_times(cmd, env)
        heavy = ", ".join(f"{m} {ms:.0f} ms" for m, ms in heavy_imports(rows)) or "none"
        top = ", ".join(f"{m} {ms:.0f} ms" for m, ms in top_imports(rows)) or "none"
        print(
            f"{name:16s} wall {statistics.median(walls):.3f} s  cpu {statistics.median(cpus):.3f} s"
            f"  (median of {args.runs}; cpu min {min(cpus):.3f} max {max(cpus):.3f})\n"
            f"{'':16s} heavy packages: {heavy}\n{'':16s} heaviest imports: {top}"
        )


if __name__ == "__main__":
    main()
