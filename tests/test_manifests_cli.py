"""Subject manifests (pydantic, errors naming file and field) and CLI conventions (exit codes, one-line errors)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.errors import ManifestError
from pipeline.subject import find_subject, load_subject, manifests_dir

ROOT = Path(__file__).resolve().parents[1]
GOOD = (ROOT / "manifests" / "demo-skirt.yaml").read_text()


def write(tmp: Path, name: str, text: str) -> Path:
    p = tmp / f"{name}.yaml"
    p.write_text(text)
    return p


def test_demo_manifests_are_valid() -> None:
    ids = sorted(p.stem for p in manifests_dir().glob("*.yaml"))
    assert {"demo-skirt", "demo-dress", "demo-longdress"} <= set(ids)
    for i in ("demo-skirt", "demo-dress", "demo-longdress"):
        s = find_subject(i)
        assert sum(q.frames for q in s.frames.sequences) >= 64 and s.frames.scan_points >= 40000
        assert s.splits()["test"] > 0 and s.garment_spec().type == i.removeprefix("demo-")


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda t: t.replace("source: demo", "source: demo\nbogus: 1"), "bogus: unknown key"),
        (lambda t: t.replace("gender: 1.0", "gender: 7"), "body.phenotype.gender"),
        (lambda t: t.replace("kind: walk", "kind: moonwalk"), "frames.sequences.1.kind"),
        (lambda t: t.replace("frames: 36", "frames: -3"), "frames.sequences.1.frames"),
        (lambda t: t.replace("resolution: 1024", "resolution: big"), "stages.render.resolution"),
        (lambda t: t.replace("type: skirt", "type: cape"), "garment.type: unknown garment type"),
        (lambda t: t.replace("type: skirt", "type: skirt\n  flare: 9"), "garment.flare"),
        (
            lambda t: t.replace("segment: {backend: auto}", "segment: {geometric: {seed_distance: -1}}"),
            "stages.segment.geometric.seed_distance",
        ),
        (
            lambda t: t.replace(
                "shards: {frames_per_shard: 32}", "shards: {frames_per_shard: 32}\n  cutmap: {colsing: true}"
            ),
            "stages.cutmap.colsing: unknown key",
        ),
        (
            lambda t: t.replace("segment: {backend: auto}", "segment: {sam_encoder: /no/such.onnx}"),
            "stages.segment.sam_encoder: file not found",
        ),
    ],
)
def test_manifest_errors_name_file_and_field(tmp_path: Path, edit, field: str) -> None:
    p = write(tmp_path, "demo-skirt", edit(GOOD))
    with pytest.raises(ManifestError) as e:
        load_subject(p)
    msg = str(e.value)
    assert msg.startswith(str(p)) and field in msg and "\n" not in msg


def test_id_must_match_file_name(tmp_path: Path) -> None:
    with pytest.raises(ManifestError, match="id: 'demo-skirt' must match"):
        load_subject(write(tmp_path, "other", GOOD))


def test_invalid_yaml(tmp_path: Path) -> None:
    with pytest.raises(ManifestError, match=r"line \d+: invalid YAML"):
        load_subject(write(tmp_path, "demo-skirt", "id: [unclosed\n"))


def cli(*args: str, cache: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    e = dict(os.environ, FREECLOTH_CACHE=str(cache), **(env or {}))
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True, env=e)


def test_help_lists_commands(tmp_path: Path) -> None:
    r = cli("--help", cache=tmp_path)
    assert r.returncode == 0
    for c in ("preprocess", "cutmap", "train", "eval", "inspect", "subjects"):
        assert c in r.stdout


def test_every_command_has_help(tmp_path: Path) -> None:
    for c in (["preprocess", "subject"], ["cutmap"], ["train"], ["eval"], ["inspect"], ["subjects"]):
        r = cli(*c, "--help", cache=tmp_path)
        assert r.returncode == 0 and "Usage" in r.stdout, c


def test_user_error_is_one_line_exit_1(tmp_path: Path) -> None:
    r = cli("preprocess", "subject", "no-such-subject", cache=tmp_path)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown subject 'no-such-subject'" in lines[0] and "Traceback" not in r.stderr


def test_bad_manifest_at_cli(tmp_path: Path) -> None:
    p = write(tmp_path, "demo-skirt", GOOD.replace("gender: 1.0", "gender: 7"))
    r = cli("preprocess", "subject", str(p), cache=tmp_path / "c")
    assert r.returncode == 1 and str(p) in r.stderr and "body.phenotype.gender" in r.stderr
    assert "Traceback" not in r.stderr


def test_debug_shows_traceback(tmp_path: Path) -> None:
    r = cli("--debug", "preprocess", "subject", "no-such-subject", cache=tmp_path)
    assert r.returncode == 1 and "Traceback" in r.stderr


def test_usage_error_exit_2(tmp_path: Path) -> None:
    r = cli("inspect", "--no-such-flag", cache=tmp_path)
    assert r.returncode == 2


def test_subjects_json(tmp_path: Path) -> None:
    r = cli("subjects", "--json", cache=tmp_path)
    assert r.returncode == 0
    rows = {row["id"]: row for row in json.loads(r.stdout)}
    assert rows["demo-longdress"]["garment"] == "longdress"
    assert rows["demo-skirt"]["train"] + rows["demo-skirt"]["test"] == rows["demo-skirt"]["frames"]


def test_inspect_empty_cache_and_unknown_target(tmp_path: Path) -> None:
    assert cli("inspect", cache=tmp_path).returncode == 0
    r = cli("inspect", "nobody", cache=tmp_path)
    assert r.returncode == 1 and "not a cached subject" in r.stderr
