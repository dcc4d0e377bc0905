"""Fuzzing the subject manifests: random YAML trees, structural mutations of the demo manifests, raw byte damage.

Invariant (tests/fuzzing.py): a manifest either loads (and then plans every stage key) or fails with a one-line
ManifestError naming the file — never another exception.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from fuzzing import assert_one_line, fuzz, mutate, paths
from hypothesis import given
from hypothesis import strategies as st

from pipeline.dag import PIPELINE
from pipeline.errors import FreeclothError, ManifestError
from pipeline.subject import Subject, load_subject

ROOT = Path(__file__).resolve().parents[1]
DEMOS = {p.stem: p.read_text() for p in sorted((ROOT / "manifests").glob("demo-*.yaml"))}

scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(10**12), 10**12)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12)
    | st.sampled_from(["skirt", "dress", "walk", "rest", "train", "test", "anny", "smplx", "sam", "auto", "demo"])
)
trees = st.recursive(
    scalars,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=10), kids, max_size=4),
    max_leaves=12,
)


def check(path: Path) -> Subject | None:
    """Load, and for a loaded subject plan every key: a result or a one-line error naming the file."""
    try:
        s = load_subject(path)
    except FreeclothError as e:
        assert isinstance(e, ManifestError), f"{type(e).__name__}: {e}"
        assert_one_line(e, path)
        return None
    try:
        keys = [p.key for p in PIPELINE.plan(s, ["shards"])]
    except FreeclothError as e:  # plan-time problems (files that vanished, inconsistent choices) name the subject
        msg = str(e)
        assert "\n" not in msg and (s.id in msg or str(path) in msg), msg
        return s
    assert len(keys) == len(set(keys)) == len(PIPELINE.stages)
    return s


@fuzz(60)
@given(tree=trees)
def test_random_yaml_trees(tmp_path_factory, tree: Any) -> None:
    p = tmp_path_factory.mktemp("m") / "demo-skirt.yaml"
    p.write_text(yaml.safe_dump(tree))
    check(p)


@fuzz(120)
@given(data=st.data(), name=st.sampled_from(sorted(DEMOS)))
def test_mutated_demo_manifests(tmp_path_factory, data: st.DataObject, name: str) -> None:
    doc = yaml.safe_load(DEMOS[name])
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        path = data.draw(st.sampled_from(paths(doc)), label="path")
        op = data.draw(st.sampled_from(["replace", "delete", "add"]), label="op")
        doc = mutate(doc, path, op, data.draw(trees, label="value"), "bogus")
    p = tmp_path_factory.mktemp("m") / f"{name}.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    s = check(p)
    if s is not None and doc == yaml.safe_load(DEMOS[name]):  # unchanged: the demo subject itself
        assert s.id == name


@fuzz(60)
@given(
    name=st.sampled_from(sorted(DEMOS)),
    pos=st.floats(0, 1),
    junk=st.binary(min_size=1, max_size=8),
    cut=st.booleans(),
)
def test_byte_damage(tmp_path_factory, name: str, pos: float, junk: bytes, cut: bool) -> None:
    raw = DEMOS[name].encode()
    i = int(pos * (len(raw) - 1))
    damaged = raw[:i] if cut else raw[:i] + junk + raw[i + len(junk) :]
    p = tmp_path_factory.mktemp("m") / f"{name}.yaml"
    p.write_bytes(damaged)
    check(p)
