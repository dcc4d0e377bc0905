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


# What the model may import of preprocessing: errors, the readers, atomic I/O and the body layer's public helpers.
MODEL_MAY_IMPORT = {
    "pipeline.errors",
    "pipeline.readers",
    "pipeline.engine.io",
    "pipeline.engine.progress",  # the shared progress bar, no preprocessing
    "pipeline.body.parts",
    "pipeline.body.sdf",
    "pipeline.body.geometry",
    "pipeline.body.reconstruct",
}


def test_model_reaches_preprocessing_only_through_its_public_surface() -> None:
    for p in (ROOT / "model").rglob("*.py"):
        bad = {m for m in _imports(p) if m.startswith("pipeline") and m not in MODEL_MAY_IMPORT}
        assert not bad, f"{p.relative_to(ROOT)} imports {bad}"


def test_dag_declaration_imports_nothing_heavy() -> None:
    code = (
        "import sys; import pipeline.dag, pipeline.subject, pipeline.engine; "
        "print(sorted(m for m in ('torch', 'trimesh', 'anny', 'pyarrow', 'warp', 'cv2') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]"
