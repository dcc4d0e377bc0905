"""What the fuzz suite (tests/test_fuzz_*.py) shares: its settings and its invariant.

Invariant for every reader: a correct result, or a one-line `FreeclothError` naming the file — never another
exception (a traceback at the CLI), never a silent wrong read.

Default (inside `make test`): a bounded run, derandomized so CI is reproducible. `make fuzz` sets FREECLOTH_FUZZ=long:
FREECLOTH_FUZZ_SCALE (default 25) times more examples per test, freshly random each run (a failure prints the
`@reproduce_failure` blob to replay it).
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, settings

from pipeline.errors import FreeclothError

LONG = os.environ.get("FREECLOTH_FUZZ") == "long"
SCALE = int(os.environ.get("FREECLOTH_FUZZ_SCALE", "25"))


def fuzz(examples: int) -> settings:
    """Settings of one fuzz test: `examples` per default run (x SCALE in the long run), no deadline (the machine is
    shared), no example database (nothing written into the checkout)."""
    return settings(
        max_examples=examples * (SCALE if LONG else 1),
        deadline=None,
        derandomize=not LONG,
        database=None,
        print_blob=LONG,
        suppress_health_check=list(HealthCheck),
    )


def assert_one_line(exc: BaseException, path: Path | str) -> None:
    """`exc` is a FreeclothError whose message is one line naming `path` (its full path or its file name)."""
    assert isinstance(exc, FreeclothError), f"{type(exc).__name__}: {exc}"
    msg = str(exc)
    assert "\n" not in msg, msg
    assert str(path) in msg or Path(path).name in msg, f"{path} not named in: {msg}"


def mutate(doc: dict, path: tuple, op: str, value: Any, root_key: str | None = None) -> dict:
    """A deep copy of `doc` with the value at `path` deleted (op "delete"), given an unknown key / item ("add") or
    replaced by `value`; the empty path leaves `doc` as it is, or with `op` "add" and `root_key` adds that key."""
    doc = copy.deepcopy(doc)
    if not path:
        return {**doc, root_key: value} if op == "add" and root_key else doc
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    last = path[-1]
    if op == "delete":
        del parent[last]
    elif op == "add" and isinstance(parent[last], dict):
        parent[last]["zz_unknown"] = value
    elif op == "add" and isinstance(parent[last], list):
        parent[last].append(value)
    else:
        parent[last] = value
    return doc


def paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path into a nested dict / list document (the empty path included), for `mutate`."""
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += paths(v, (*prefix, i))
    return out
