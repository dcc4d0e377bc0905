"""`freecloth preprocess all [PATTERN]`: build every manifest's artifacts (or those whose id or path matches a glob)
on the local fork pool or on Ray (`pipeline.engine.executors`); a failing subject is one line, the others finish."""

from __future__ import annotations

import fnmatch
import glob
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline.errors import FreeclothError


def select_subjects(pattern: str | None) -> tuple[list[Any], list[str]]:
    """(subjects, errors): every manifest in manifests_dir(), or those matching `pattern` — a glob over ids
    ('demo-*') or over manifest paths ('some/dir/*.yaml'). Invalid manifests become one error line each."""
    from pipeline.errors import ManifestError
    from pipeline.subject import all_subjects, load_subject, manifests_dir

    if pattern is not None and ("/" in pattern or pattern.endswith((".yaml", ".yml"))):
        found: list[tuple[Path, Any]] = []
        for p in sorted(Path(q) for q in glob.glob(pattern)):
            try:
                found.append((p, load_subject(p)))
            except ManifestError as e:
                found.append((p, e))
    else:
        found = [(p, s) for p, s in all_subjects() if pattern is None or fnmatch.fnmatch(p.stem, pattern)]
    if not found:
        raise FreeclothError(f"no subject manifest matches '{pattern or '*'}' (manifests in {manifests_dir()})")
    subjects = [s for _, s in found if not isinstance(s, Exception)]
    errors = [str(s) for _, s in found if isinstance(s, Exception)]
    return subjects, errors


def preprocess_all_command(
    pattern: str | None,
    until: str,
    force: list[str],
    executor: Any,
    cache: Any,
    reporter_factory: Callable[[], Any],
    console: Any,
    err_console: Any,
) -> int:
    """Run the DAG up to `until` for the selected subjects on `executor`; print one row per subject and one error
    line per failure. Returns the exit code (1 when any subject or manifest failed)."""
    from pipeline.dag import PIPELINE
    from pipeline.engine.batch import run_subjects

    subjects, errors = select_subjects(pattern)
    PIPELINE.upstream([until])  # an unknown --until fails before any work
    try:
        with reporter_factory() as rep:
            outcomes = run_subjects(PIPELINE, subjects, cache, [until], executor, rep, force)
    finally:
        close = getattr(executor, "close", None)
        if close is not None:
            close()
    for o in outcomes:
        if o.results is None:
            console.print(f"  {o.subject:<20} FAILED  {o.seconds:7.2f} s", markup=False)
            continue
        ran = [n for n, r in o.results.items() if r.status == "ran"]
        status = f"ran {len(ran)}" if ran else "cached"
        console.print(f"  {o.subject:<20} {status:<7} {o.seconds:7.2f} s", markup=False)
    for line in errors + [o.error for o in outcomes if o.error]:
        err_console.print(f"error: {line}", markup=False, highlight=False)
    n_ok = sum(o.results is not None for o in outcomes)
    console.print(f"{n_ok} of {len(outcomes) + len(errors)} subjects built ({executor.name} executor)", markup=False)
    return 1 if errors or n_ok < len(outcomes) else 0
