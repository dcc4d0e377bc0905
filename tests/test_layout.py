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
# and the garment type, now also a shards param, in subject.json); body … cutmap unchanged.
DEMO_KEYS = {
    "demo-skirt": {
        "body": "19bf3e215ae035de037b3a0699ca301335447a748212022fc94dbe0b914c784d",
        "frames": "874dfb5c4440642cf4fcefa62e2540d71c4a16920f104739bd202b78e5ce0095",
        "render": "fbf13a98b99298012f6837f1628cae40d09baaa6195d528cfd41aa55ac9936a7",
        "segment": "3c86cdb940cc39b09dfb97423e03326d8e6736055c2d18c9afe4bfdd634402b1",
        "cutmap": "d71b33de4a61d05699880c3ac5741f861a6e43a51a27cf9e87aebf373867cfbf",
        "shards": "faeec99db614ec4a7aeb19b53463c47480d62237ae9f001d03b3ac29d6bc8800",
    },
    "demo-dress": {
        "body": "19bf3e215ae035de037b3a0699ca301335447a748212022fc94dbe0b914c784d",
        "frames": "55c4fca83f736b5ae13ac1aa98a748bb94bfe4a9ae39c7512fd4c689cebe3981",
        "render": "801472c8962eca6ca4ddc641acb915a49c568b296bba52c51671e2287a57dda9",
        "segment": "d0a1d90f9bbc5a7c697454cd59708b0cca2a12187477fbfb77badc27121ef562",
        "cutmap": "a0d5121deccd82b55b5136313cd9bca0e724abfd11d3618355207f3097f86ae5",
        "shards": "040317f12e9360c1bbab84453ccbfba0a6e63eab024dac80d037bbab1d00906a",
    },
    "demo-longdress": {
        "body": "19bf3e215ae035de037b3a0699ca301335447a748212022fc94dbe0b914c784d",
        "frames": "6d02ee4b17d79f6dabbfa388e6d2da9549bababbb53b5107716fd1f6c47f0f18",
        "render": "7f5cff10d26f815cc5aad6f0bca1441d1dd7cc5223e91ba294eced1d3d46a9d4",
        "segment": "8fcee99bfcad6148bcd587feafb95a0e2dfecdfa0b0017ab643d56809d9b3cb0",
        "cutmap": "2eeaa88dfad86229ddb24c09abada626942803494105df1eb07fb06d2af17857",
        "shards": "d7d211f9ef03803b8e110e0bb81688811b41dc3eed4e02afd45270c19e63a5f6",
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
