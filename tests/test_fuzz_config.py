"""Fuzzing the training config schema (`--config` files, model widths included) and the CLI's options.

Invariant (tests/fuzzing.py), as for the manifests: a config either loads into a `TrainConfig` whose model config
builds, or fails with a one-line FreeclothError naming the file; a command line either runs, or ends with one line
on stderr (exit 1 for a user error, 2 for a usage error: an unknown option, a bad type or range) — never a traceback.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml
from fuzzing import assert_one_line, fuzz, mutate, paths
from hypothesis import given
from hypothesis import strategies as st

from commands.train import make_config
from model.net.config import ModelConfig
from model.train.config import TrainConfig
from pipeline.errors import FreeclothError

scalars = (
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12)
    | st.sampled_from(["official", "tiny", "garment", "mirror-swap", "posed-x", "plane", "point", "auto", "cpu"])
)
trees = st.recursive(
    scalars,
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=10), kids, max_size=4),
    max_leaves=12,
)
# a full config as a user might start from: every TrainConfig field and every model field of the tiny preset
BASE = {**TrainConfig.from_preset("tiny").model_dump(mode="json"), "model": ModelConfig.tiny().to_dict()}
BASE["model"].pop("name")


def check_config(path: Path) -> TrainConfig | None:
    """Load `path` as `--config` of the tiny preset: a config whose model config builds and round-trips, or a
    one-line FreeclothError naming the file."""
    try:
        cfg = make_config("tiny", path)
    except FreeclothError as e:
        assert_one_line(e, path)
        return None
    mc = cfg.get_model_config()
    assert ModelConfig.from_dict(mc.to_dict()) == mc
    for v in (cfg.lr_deformer, cfg.lr_generator, cfg.lr_codes, cfg.flip_prob, cfg.loss.chamfer):
        assert math.isfinite(v)  # a NaN never gets through
    assert 0 <= cfg.seed < 2**32
    return cfg


@fuzz(60)
@given(tree=trees, suffix=st.sampled_from([".yaml", ".json"]))
def test_random_config_trees(tmp_path_factory, tree: Any, suffix: str) -> None:
    p = tmp_path_factory.mktemp("c") / f"train{suffix}"
    p.write_text(yaml.safe_dump(tree) if suffix == ".yaml" else json.dumps(tree))
    check_config(p)


@fuzz(150)
@given(data=st.data())
def test_mutated_full_configs(tmp_path_factory, data: st.DataObject) -> None:
    doc = copy.deepcopy(BASE)
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        path = data.draw(st.sampled_from(paths(doc)), label="path")
        op = data.draw(st.sampled_from(["replace", "delete", "add"]), label="op")
        doc = mutate(doc, path, op, data.draw(trees, label="value"))
    p = tmp_path_factory.mktemp("c") / "train.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    cfg = check_config(p)
    if doc == BASE:
        assert cfg is not None


@fuzz(40)
@given(data=st.data())
def test_duplicated_lines_are_errors(tmp_path_factory, data: st.DataObject) -> None:
    """A key given twice (at any depth) is an error naming the line, never a silent replacement."""
    lines = yaml.safe_dump(BASE, sort_keys=False).splitlines()
    tops = [i for i, ln in enumerate(lines) if ln and not ln.startswith(" ") and ":" in ln]
    i = data.draw(st.sampled_from(tops))
    j = i + 1
    while j < len(lines) and lines[j].startswith(" "):
        j += 1
    block = lines[i:j]
    p = tmp_path_factory.mktemp("c") / "train.yaml"
    p.write_text("\n".join(lines + block) + "\n")
    with pytest.raises(FreeclothError, match=r"duplicate key") as e:
        make_config("tiny", p)
    assert_one_line(e.value, p)


# ---------------------------------------------------------------------------------------------- CLI options
INT = "int"
FLOAT = "float"
TEXT = "text"
FLAG = "flag"
COMMANDS: dict[tuple[str, ...], dict[str, str]] = {
    ("preprocess", "subject", "SUBJ"): {"--until": TEXT, "--force": TEXT, "--workers": INT, "--executor": TEXT},
    ("preprocess", "all"): {"--until": TEXT, "--workers": INT, "--executor": TEXT},
    ("cutmap", "SUBJ"): {"--viz": FLAG, "--segmenter": TEXT, "--out": TEXT},
    ("subjects",): {"--json": FLAG, "--check": TEXT},
    ("inspect",): {"--verify": FLAG, "--json": FLAG},
    ("status",): {"--json": FLAG},
    ("gc",): {"--dry-run": FLAG, "--keep": TEXT, "--json": FLAG},
    ("export", "SUBJ", "OUT"): {"--force": FLAG},
    ("train", "SUBJ"): {
        "--preset": TEXT,
        "--epochs": INT,
        "--device": TEXT,
        "--resume": FLAG,
        "--ablation": TEXT,
        "--dry-run": FLAG,
        "--seed": INT,
        "--amp": FLAG,
        "--executor": TEXT,
        "--workers": INT,
        "--config": TEXT,
    },
    ("eval", "RUN"): {
        "--split": TEXT,
        "--frames": INT,
        "--protocol": TEXT,
        "--resolution": INT,
        "--splat": TEXT,
        "--splat-shape": TEXT,
        "--mesh": FLAG,
    },
    ("view", "SUBJ"): {
        "--split": TEXT,
        "--frame": INT,
        "--port": INT,
        "--frames": INT,
        "--layout": TEXT,
        "--colors": TEXT,
        "--layers": TEXT,
        "--export": TEXT,
    },
}
argv_text = st.text(st.characters(blacklist_categories=["Cs"], blacklist_characters="\x00"), max_size=20)
numbers = st.one_of(
    st.integers(-(2**66), 2**66).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(str),
    st.sampled_from(["0", "-1", "1", "65536", "4294967296", "1e3", "nan", "", "x" * 5000]),
)


def run_cli(argv: list[str], cache: Path, manifests: Path) -> tuple[int, str]:
    """`freecloth ARGV` in this process (the same `main` as the console script): (exit code, stderr)."""
    import cli

    err, out = io.StringIO(), io.StringIO()
    old = sys.argv
    sys.argv = ["freecloth", "--cache-dir", str(cache), *argv]
    code: Any = 0
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out), pytest.MonkeyPatch.context() as mp:
            mp.setenv("FREECLOTH_MANIFESTS", str(manifests))
            mp.setenv("COLUMNS", "200")
            try:
                cli.main()
            except SystemExit as e:
                code = e.code
    finally:
        sys.argv = old
    return int(code or 0), err.getvalue()


@fuzz(200)
@given(data=st.data())
def test_cli_options_one_line_no_traceback(tmp_path_factory, data: st.DataObject) -> None:
    """Any values for any command's options (and an unknown option now and then), on an empty cache with no
    manifests, so that no command gets to real work: one line and exit 1 or 2, or success."""
    root = tmp_path_factory.mktemp("cli")
    (root / "manifests").mkdir()
    cmd = data.draw(st.sampled_from(sorted(COMMANDS)), label="command")
    argv = [{"SUBJ": "nobody", "OUT": str(root / "out"), "RUN": str(root / "no-run")}.get(w, w) for w in cmd]
    opts = COMMANDS[cmd]
    for name in data.draw(st.lists(st.sampled_from(sorted(opts)), max_size=4, unique=True), label="options"):
        kind = opts[name]
        if kind == FLAG:
            argv.append(name)
        else:
            argv += [name, data.draw(numbers if kind in (INT, FLOAT) else argv_text | numbers, label=name)]
    if data.draw(st.booleans(), label="unknown option"):
        argv.append(data.draw(st.sampled_from(["--no-such", "-z", "--epochs="]), label="junk"))
    code, err = run_cli(argv, root / "cache", root / "manifests")
    assert "Traceback" not in err, err[-3000:]
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if code != 0:
        assert code in (1, 2), (code, err[-2000:])
        assert len(lines) == 1 and lines[0].startswith("error: "), err[-2000:]
        assert len(lines[0]) <= 820, lines[0][:900]


@pytest.mark.parametrize(
    "argv,want",
    [
        (["train", "x", "--epochs", "0"], "error: Invalid value for '--epochs'"),
        (["train", "x", "--seed", "-1"], "error: Invalid value for '--seed'"),
        (["train", "x", "--seed", str(2**32)], "error: Invalid value for '--seed'"),
        (["preprocess", "subject", "x", "--workers", "0"], "error: Invalid value for '--workers'"),
        (["view", "x", "--port", "70000"], "error: Invalid value for '--port'"),
        (["eval", "x", "--frames", "-3"], "error: Invalid value for '--frames'"),
    ],
)
def test_option_range_errors_exit_2(tmp_path: Path, argv: list[str], want: str) -> None:
    (tmp_path / "m").mkdir()
    code, err = run_cli(argv, tmp_path / "c", tmp_path / "m")
    assert code == 2 and err.strip().startswith(want), err


def test_nan_and_seed_and_duplicates_in_a_config_say_what(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    for text, want in [
        ("flip_prob: .nan\n", "flip_prob: not a number (NaN)"),
        ("loss:\n  chamfer: .nan\n", "loss.chamfer: not a number (NaN)"),
        ("seed: -1\n", "seed: Input should be greater than or equal to 0"),
        (f"seed: {2**40}\n", "seed: Input should be less than or equal to 4294967295"),
        ("model:\n  decoder:\n    hidden: -4\n", "model: model config: decoder.hidden: must be a positive integer"),
        ("model:\n  generator:\n    grid: [2]\n", "model: model config: generator.grid: expected 2 values"),
        ("loss:\n  chamfer: 1\nloss:\n  normal: 2\n", "line 3: duplicate key 'loss'"),
    ]:
        p.write_text(text)
        with pytest.raises(FreeclothError) as e:
            make_config("tiny", p)
        assert str(e.value).startswith(f"{p}: ") and want in str(e.value), (text, str(e.value))


COMMAND_LINES = [
    ["inspect"], ["status"], ["gc", "--dry-run"], ["gc"], ["export", "s", "OUT"], ["train", "s", "--dry-run"],
    ["train", "s"], ["preprocess", "subject", "s"], ["preprocess", "all"], ["cutmap", "s"], ["eval", "RUN"],
    ["view", "s", "--export", "OUT"],
]  # fmt: skip


@pytest.mark.parametrize("cache_kind", ["file", "devnull", "under-a-file"])
def test_a_file_as_cache_dir_is_one_line_for_every_command(tmp_path: Path, cache_kind: str) -> None:
    from conftest import write_small_manifest

    (tmp_path / "m").mkdir()
    write_small_manifest(tmp_path / "m", "s")  # a real subject: each command gets as far as the cache
    f = tmp_path / "a-file"
    f.write_bytes(b"not a cache")
    cache = {"file": f, "devnull": Path("/dev/null"), "under-a-file": f / "sub"}[cache_kind]
    named = Path("/dev/null") if cache_kind == "devnull" else f
    for argv in COMMAND_LINES:
        argv = [str(tmp_path / "x") if a in ("OUT", "RUN") else a for a in argv]
        code, err = run_cli(argv, cache, tmp_path / "m")
        assert code == 1 and err.strip() == (
            f"error: {named}: not a folder, so it cannot hold the cache (--cache-dir, FREECLOTH_CACHE)"
        ), (argv, err[-1000:])
    assert f.read_bytes() == b"not a cache"


def test_error_lines_stay_short_and_keep_the_field(tmp_path: Path) -> None:
    (tmp_path / "m").mkdir()
    long_id = "x" * 10_000
    code, err = run_cli(["preprocess", "subject", long_id], tmp_path / "c", tmp_path / "m")
    assert code == 1 and len(err.strip()) < 400 and err.startswith("error: unknown subject 'xxx"), err[:500]
    assert "(10002 chars)" in err  # says how long the cut value was
    ckpt = tmp_path / "last.pt"
    ckpt.write_bytes(b"not a checkpoint")
    from model.train.checkpoints import load_checkpoint

    with pytest.raises(FreeclothError) as e:
        load_checkpoint(ckpt)
    assert str(e.value).startswith(f"{ckpt}: unreadable checkpoint (") and len(str(e.value)) < 120 + len(str(ckpt))


def test_manifest_values_checked_for_meaning(tmp_path: Path) -> None:
    """A seed numpy will not take, NaN, a duplicated section, a cut map with no loose part: one line each, at load."""
    from conftest import SMALL_MANIFEST

    from pipeline.subject import load_subject

    good = SMALL_MANIFEST.format(id="t", garment="skirt")
    p = tmp_path / "t.yaml"
    for text, want in [
        (good.replace("seed: 5", "seed: -5"), "frames.sequences.2.seed: Input should be greater than or equal to 0"),
        (good.replace("scan_points: 8000", "scan_points: .nan"), "frames.scan_points: not a number (NaN)"),
        (good + "stages:\n  render: {resolution: 256}\n", "duplicate key 'stages'"),
        (good + "  cutmap: {loose_parts: []}\n", "stages.cutmap.loose_parts: empty: no part could be generated"),
        (good + "  cutmap: {loose_parts: [0, 42]}\n", "stages.cutmap.loose_parts: unknown part code(s) [42]"),
    ]:
        p.write_text(text)
        with pytest.raises(FreeclothError) as e:
            s = load_subject(p)
            s.stage_models()
        assert want in str(e.value) and "\n" not in str(e.value), (want, str(e.value))
