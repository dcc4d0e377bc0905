"""The layout is the architecture: pure moves keep every artifact key; the engine imports no stage; the model reaches
preprocessing only through its public surface; the DAG declaration stays light."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.dag import PIPELINE, STAGES
from pipeline.engine import Pipeline, Stage
from pipeline.subject import find_subject

ROOT = Path(__file__).resolve().parents[1]

# Keys of the demo DAG planned before the restructure into engine / body / sources / stages (issue 10). A change of
# these means a stage's params or version changed: bump deliberately and update them together.
# shards: v5 (Parquet page checksums + column CRCs), then v6 (issue 11: the condition sample-set pool in subject.npz
# and the garment type, now also a shards param, in subject.json), then v7 (issue 11: shard schema 3, flat float32
# component columns for the loader's decode speed), then v8 (issue 11: scan floats uncompressed).
# segment: v2 (issue 12: welded scans' garment rim at half its
# step; exact demo masks unchanged), so cutmap and shards keys follow; body … render unchanged.
DEMO_KEYS = {
    "demo-skirt": {
        "body": "19bf3e215ae035de037b3a0699ca301335447a748212022fc94dbe0b914c784d",
        "frames": "874dfb5c4440642cf4fcefa62e2540d71c4a16920f104739bd202b78e5ce0095",
        "render": "fbf13a98b99298012f6837f1628cae40d09baaa6195d528cfd41aa55ac9936a7",
        "segment": "092996bebd6068c1be8a601548c26209219414c8c881a13e002ab5eacc082325",
        "cutmap": "0f0f8205b4b8b82a41a8393b66acf730cad84b075ead2cd8c9af1cd4876b9055",
        "shards": "63a1b81c8f0619ac831c6862c3ee8da10a8762ee999becb3b34cf1e7a54dfb3d",
    },
    "demo-dress": {
        "body": "19bf3e215ae035de037b3a0699ca301335447a748212022fc94dbe0b914c784d",
        "frames": "55c4fca83f736b5ae13ac1aa98a748bb94bfe4a9ae39c7512fd4c689cebe3981",
        "render": "801472c8962eca6ca4ddc641acb915a49c568b296bba52c51671e2287a57dda9",
        "segment": "77d50632815a938405795ed43bdf67d2395de79c63e8aab5ef1247e25d219f24",
        "cutmap": "68125b379c1dce919f0378fc77e91d76105874808bb6e3ae64f5f25023b0e942",
        "shards": "27c72b9308d5409efa1585bff0298259b72c7a4e929f5e0c5c251eeca96a13da",
    },
    "demo-longdress": {
        "body": "19bf3e215ae035de037b3a0699ca301335447a748212022fc94dbe0b914c784d",
        "frames": "6d02ee4b17d79f6dabbfa388e6d2da9549bababbb53b5107716fd1f6c47f0f18",
        "render": "7f5cff10d26f815cc5aad6f0bca1441d1dd7cc5223e91ba294eced1d3d46a9d4",
        "segment": "e0471cfbd12a1169ba0228cbf0716f5c4b96296372cde2d0ea303eaed989d533",
        "cutmap": "ffbf511a2bd4278f9c9e863d4b067a0e2dd52043d88b4cb7b0dc4952a4cafa51",
        "shards": "728627dc4776dea56a1778e2cd3895b6e195810ad53bdb7631ba8958fc61e8de",
    },
}


@pytest.mark.parametrize("subject", sorted(DEMO_KEYS))
def test_demo_keys_survive_the_move(subject: str) -> None:
    planned = {p.stage.name: p.key for p in PIPELINE.plan(find_subject(subject), ["shards"])}
    assert planned == DEMO_KEYS[subject]


def test_a_version_bump_changes_that_stage_and_downstream_only() -> None:
    bumped = tuple(
        Stage(s.name, s.version + "x", s.inputs, s.params_for, s.run, s.outputs) if s.name == "cutmap" else s
        for s in STAGES
    )
    planned = {p.stage.name: p.key for p in Pipeline(bumped).plan(find_subject("demo-skirt"), ["shards"])}
    same = {k for k, v in planned.items() if v == DEMO_KEYS["demo-skirt"][k]}
    assert same == {"body", "frames", "render", "segment"}


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


def test_engine_imports_no_stage() -> None:
    for p in (ROOT / "pipeline" / "engine").glob("*.py"):
        bad = {m for m in _imports(p) if m.startswith(("pipeline.stages", "pipeline.sources", "pipeline.body"))}
        assert not bad, f"{p.name} imports {bad}"


# What the model may import of preprocessing: the ground floor (errors, atomic I/O, the progress bar), the readers
# and the body layer's public helpers.
MODEL_MAY_IMPORT = {
    "pipeline.errors",
    "pipeline.io",
    "pipeline.progress",
    "pipeline.readers",
    "pipeline.body.parts",
    "pipeline.body.sdf",
    "pipeline.body.geometry",
    "pipeline.body.reconstruct",
}


def test_model_reaches_preprocessing_only_through_its_public_surface() -> None:
    for p in (ROOT / "model").rglob("*.py"):
        bad = {m for m in _imports(p) if m.startswith("pipeline") and m not in MODEL_MAY_IMPORT}
        assert not bad, f"{p.relative_to(ROOT)} imports {bad}"


def test_model_imports_nothing_from_the_engine() -> None:
    """The model is independent of the cache engine: it stands on the ground floor (`pipeline.io`,
    `pipeline.progress`, `pipeline.errors`) and reads artifacts through `pipeline.readers`."""
    for p in (ROOT / "model").rglob("*.py"):
        bad = {m for m in _imports(p) if m == "pipeline.engine" or m.startswith("pipeline.engine.")}
        assert not bad, f"{p.relative_to(ROOT)} imports {bad}"
        assert "pipeline.engine" not in p.read_text(), f"{p.relative_to(ROOT)} names pipeline.engine"


def _module_file(name: str) -> Path | None:
    base = ROOT.joinpath(*name.split("."))
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.is_file():
            return cand
    return None


def test_the_models_preprocessing_surface_reaches_no_engine_even_indirectly() -> None:
    """What the model may import of preprocessing, followed through every project import it makes (packages'
    ``__init__`` included), never loads the cache engine."""
    seen: set[str] = set()
    todo = sorted(MODEL_MAY_IMPORT)
    while todo:
        name = todo.pop()
        parts = name.split(".")
        for i in range(1, len(parts) + 1):  # a module's packages are imported first
            mod = ".".join(parts[:i])
            if mod in seen or _module_file(mod) is None:
                continue
            seen.add(mod)
            assert not mod.startswith("pipeline.engine"), f"the model's surface reaches {mod} (via {name})"
            todo.extend(m for m in _imports(_module_file(mod)) if m.split(".")[0] in ("pipeline", "model"))  # type: ignore[arg-type]
    assert "pipeline.readers" in seen


def test_the_network_imports_no_training_or_evaluation() -> None:
    """model/net is the model's lowest room: training (model/train) and evaluation (model/eval) stand on it."""
    for p in (ROOT / "model" / "net").rglob("*.py"):
        bad = {m for m in _imports(p) if m.startswith(("model.train", "model.eval", "model.export"))}
        assert not bad, f"{p.relative_to(ROOT)} imports {bad}"


# The ground floor: what every room stands on imports no room (only the stdlib, these and third-party libraries).
GROUND_FLOOR = ("errors.py", "io.py", "progress.py")


def test_ground_floor_imports_no_room() -> None:
    for name in GROUND_FLOOR:
        p = ROOT / "pipeline" / name
        bad = {m for m in _imports(p) if m.startswith("pipeline") and m != "pipeline.errors"}
        assert not bad, f"pipeline/{name} imports {bad}"


def test_dag_declaration_imports_nothing_heavy() -> None:
    code = (
        "import sys; import pipeline.dag, pipeline.subject, pipeline.engine; "
        "print(sorted(m for m in ('torch', 'trimesh', 'anny', 'pyarrow', 'warp', 'cv2') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]"


# The parameter models and label codes are the bottom floor: what a manifest validates imports no layer above.
LEAF_MAY_IMPORT = {"pydantic", "pipeline.errors", "pipeline.labels"}


def test_params_and_labels_are_leaves() -> None:
    for name in ("params.py", "labels.py", "sources/registry.py"):
        p = ROOT / "pipeline" / name
        bad = {m for m in _imports(p) if m.split(".")[0] not in sys.stdlib_module_names and m not in LEAF_MAY_IMPORT}
        assert not bad, f"pipeline/{name} imports {bad}"
    code = "import sys, pipeline.params, pipeline.subject; print('numpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "False", "loading a manifest imports numpy"


def test_sources_import_no_stage_and_no_dag() -> None:
    """Sources know no stage: they import nothing of stages/, dag.py or the engine, and none of their functions takes
    a stage's context (the stages hand them plain arguments: params, paths, a parallel map)."""
    for p in (ROOT / "pipeline" / "sources").rglob("*.py"):
        bad = {m for m in _imports(p) if m.startswith(("pipeline.stages", "pipeline.dag", "pipeline.engine"))}
        assert not bad, f"{p.relative_to(ROOT)} imports {bad}"
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                args = [*node.args.posonlyargs, *node.args.args, *node.args.kwonlyargs]
                ctx = [a.arg for a in args if a.arg == "ctx" or "StageContext" in ast.unparse(a.annotation or a)]
                assert not ctx, f"{p.relative_to(ROOT)}:{node.lineno} {node.name} takes a stage context {ctx}"


def _source_name_tests(path: Path) -> list[int]:
    """Lines comparing something with a source's name ('demo', 'resynth'): stages ask the registry instead."""
    from pipeline.sources.registry import SOURCES

    lines = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Compare) and any(isinstance(op, ast.Eq | ast.NotEq | ast.In) for op in node.ops):
            for c in [node.left, *node.comparators]:
                elts = c.elts if isinstance(c, ast.Tuple | ast.List | ast.Set) else [c]
                if any(isinstance(e, ast.Constant) and e.value in SOURCES for e in elts):
                    lines.append(node.lineno)
    return lines


def test_no_source_name_tests_outside_the_registry() -> None:
    files = [ROOT / "cli.py", *(p for d in ("pipeline", "model", "commands") for p in (ROOT / d).rglob("*.py"))]
    for p in files:
        if p.name == "registry.py":
            continue
        lines = _source_name_tests(p)
        assert not lines, f"{p.relative_to(ROOT)}:{lines} tests a source's name: ask pipeline.sources.registry"


# Rooms that may be larger than the limits, each with the reason; shrink the list, never grow it without one.
MAX_MODULE_LINES, MAX_FUNCTION_LINES = 500, 80
LARGE_MODULES = {
    "cli.py": "every command's options are declared here (typer); the bodies live in commands/",
    "commands/animate.py": "motion sources, retargeting and the video writer of one command (split pending)",
    "model/train/loop.py": "the training loop with its resume, DDP and checkpoint paths (split pending)",
    "pipeline/engine/executors.py": "the local fork pool and the Ray executor share their task protocol",
    "pipeline/sources/resynth/assets.py": "POP's and FreeCloth's asset formats, each with its checks",
}
LONG_FUNCTIONS = {
    "commands/animate.py:animate_command": "one command's steps in order (motion, posing, export), split pending",
    "pipeline/sources/resynth/assets.py:corner_uvs_from_raster": "one raster-to-UV algorithm, commented step by step",
}


def test_module_and_function_sizes() -> None:
    files = [ROOT / "cli.py", *(p for d in ("pipeline", "model", "commands") for p in (ROOT / d).rglob("*.py"))]
    too_big, too_long = [], []
    for p in files:
        rel = p.relative_to(ROOT).as_posix()
        text = p.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES and rel not in LARGE_MODULES:
            too_big.append(f"{rel} ({len(text.splitlines())} lines)")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.end_lineno is not None:
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES and f"{rel}:{node.name}" not in LONG_FUNCTIONS:
                    too_long.append(f"{rel}:{node.name} ({n} lines)")
    assert not too_big, f"modules over {MAX_MODULE_LINES} lines (split, or allow-list with a reason): {too_big}"
    assert not too_long, f"functions over {MAX_FUNCTION_LINES} lines (split, or allow-list with a reason): {too_long}"
    stale = [k for k in LARGE_MODULES if len((ROOT / k).read_text().splitlines()) <= MAX_MODULE_LINES]
    assert not stale, f"allow-listed but within the limit now (drop them): {stale}"


def test_a_new_source_is_one_registry_entry(monkeypatch: pytest.MonkeyPatch) -> None:
    """CONTRIBUTING's "a new data source": one `Source` (here a tiny one, its frames a function of this test) makes
    manifests naming it valid, gives them their own keys, and the frames stage runs its frames function."""
    import dataclasses
    from types import SimpleNamespace

    from pipeline.sources import registry
    from pipeline.stages.frames import run_frames
    from pipeline.subject import Subject

    seen: list[str] = []

    def tiny_frames(ctx: object) -> dict[str, int]:
        seen.append(ctx.params.source)  # type: ignore[attr-defined]
        return {"frames": 0}

    tiny = dataclasses.replace(registry.SOURCES["demo"], name="tiny", frames=tiny_frames)
    monkeypatch.setitem(registry.SOURCES, "tiny", tiny)
    data = find_subject("demo-skirt").model_dump(mode="json")
    subject = Subject.model_validate({**data, "id": "tiny-skirt", "source": "tiny"})
    planned = {p.stage.name: p for p in PIPELINE.plan(subject, ["shards"])}
    assert all(planned[k].key != v for k, v in DEMO_KEYS["demo-skirt"].items())  # the source is in the keys
    assert run_frames(SimpleNamespace(params=planned["frames"].params)) == {"frames": 0} and seen == ["tiny"]
    with pytest.raises(ValueError, match="Input should be 'demo' or 'resynth' or 'tiny'"):
        Subject.model_validate({**data, "source": "tinyy"})
