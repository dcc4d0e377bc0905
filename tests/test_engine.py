"""The DAG engine on toy stages: cache hits, downstream-only invalidation, atomicity, locks, tamper detection."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from pydantic import BaseModel

from pipeline.engine.cache import Cache, Pipeline, Stage, StageContext, verify


@dataclass
class Subj:
    id: str
    a: int = 1
    b: int = 2
    fail_b: bool = False


class PA(BaseModel):
    a: int


class PB(BaseModel):
    b: int
    fail: bool = False


CALLS: list[str] = []


def run_a(ctx: StageContext) -> dict:
    CALLS.append("a")
    (ctx.out_dir / "a.txt").write_text(str(ctx.params.a))
    return {"rows": 1}


def run_b(ctx: StageContext) -> dict:
    CALLS.append("b")
    a = int(ctx.inputs["a"].file("a.txt").read_text())
    (ctx.out_dir / "b.txt").write_text("partial")
    if ctx.params.fail:
        raise RuntimeError("boom")
    (ctx.out_dir / "b.txt").write_text(str(a + ctx.params.b))
    return {}


def run_c(ctx: StageContext) -> dict:
    CALLS.append("c")
    b = int(ctx.inputs["b"].file("b.txt").read_text())
    (ctx.out_dir / "c.txt").write_text(str(b * 10))
    return {}


def make_pipeline() -> Pipeline:
    return Pipeline(
        [
            Stage("a", "1", (), lambda s: PA(a=s.a), run_a, outputs=("a.txt",)),
            Stage("b", "1", ("a",), lambda s: PB(b=s.b, fail=s.fail_b), run_b, outputs=("b.txt",)),
            Stage("c", "1", ("b",), lambda s: PA(a=0), run_c, outputs=("c.txt",)),
        ]
    )


def test_cache_hit_and_downstream_invalidation(tmp_path: Path) -> None:
    cache, pipe = Cache(tmp_path), make_pipeline()
    CALLS.clear()
    r1 = pipe.run(Subj("s"), cache, ["c"])
    assert CALLS == ["a", "b", "c"]
    assert {n: r.status for n, r in r1.items()} == {"a": "ran", "b": "ran", "c": "ran"}
    assert r1["c"].artifact.file("c.txt").read_text() == "30"
    CALLS.clear()
    r2 = pipe.run(Subj("s"), cache, ["c"])
    assert CALLS == [] and all(r.status == "cached" for r in r2.values())
    # change a param of stage b: a stays cached, b and c re-run
    CALLS.clear()
    r3 = pipe.run(Subj("s", b=5), cache, ["c"])
    assert CALLS == ["b", "c"]
    assert r3["a"].key == r1["a"].key and r3["b"].key != r1["b"].key and r3["c"].key != r1["c"].key
    assert r3["c"].artifact.file("c.txt").read_text() == "60"
    # the old artifacts are still there (content addressed), refs point at the latest
    assert cache.get("c", r1["c"].key) is not None
    assert cache.ref("s", "c") == r3["c"].key


def test_force_reruns_stage_and_downstream(tmp_path: Path) -> None:
    cache, pipe = Cache(tmp_path), make_pipeline()
    pipe.run(Subj("s"), cache, ["c"])
    CALLS.clear()
    r = pipe.run(Subj("s"), cache, ["c"], force=["b"])
    assert CALLS == ["b", "c"]
    assert r["a"].status == "cached" and r["b"].status == "ran"


def test_manifest_contents(tmp_path: Path) -> None:
    cache, pipe = Cache(tmp_path), make_pipeline()
    r = pipe.run(Subj("s"), cache, ["b"])
    m = r["b"].artifact.manifest
    assert m["stage"] == "b" and m["key"] == r["b"].key and m["params"] == {"b": 2, "fail": False}
    assert m["inputs"] == {"a": {"stage": "a", "key": r["a"].key}}
    assert set(m["files"]) == {"b.txt"} and m["files"]["b.txt"]["size"] == 1
    assert "numpy" in m["libraries"] and m["wall_seconds"] >= 0
    assert r["a"].artifact.manifest["stats"] == {"rows": 1}


def test_failing_stage_leaves_nothing(tmp_path: Path) -> None:
    cache, pipe = Cache(tmp_path), make_pipeline()
    with pytest.raises(RuntimeError, match="boom"):
        pipe.run(Subj("s", fail_b=True), cache, ["c"])
    plan = {p.stage.name: p.key for p in pipe.plan(Subj("s", fail_b=True), ["c"])}
    assert cache.get("a", plan["a"]) is not None
    assert not cache.path("b", plan["b"]).exists()
    assert list((tmp_path / "tmp").iterdir()) == []


def test_unknown_force_stage(tmp_path: Path) -> None:
    from pipeline.errors import FreeclothError

    with pytest.raises(FreeclothError, match="unknown stage 'zzz'"):
        make_pipeline().run(Subj("s"), Cache(tmp_path), ["c"], force=["zzz"])


def test_verify_detects_tampering(tmp_path: Path) -> None:
    cache, pipe = Cache(tmp_path), make_pipeline()
    art = pipe.run(Subj("s"), cache, ["a"])["a"].artifact
    assert verify(art) == []
    (art.path / "a.txt").write_text("2")  # same size, different content
    problems = verify(art)
    assert len(problems) == 1 and "a.txt" in problems[0]
    (art.path / "extra.bin").write_bytes(b"x")
    assert any("extra.bin" in p for p in verify(art))


SLOW_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from pydantic import BaseModel
    from pipeline.engine import Cache, Pipeline, Stage

    class P(BaseModel):
        n: int

    class S:
        id = "s"

    def run(ctx):
        for i in range(int(sys.argv[3])):
            (ctx.out_dir / f"f{i}.txt").write_text(str(i))
            time.sleep(0.05)
        Path(sys.argv[2]).open("a").write("ran\\n")
        return {"rows": int(sys.argv[3])}

    pipe = Pipeline([Stage("slow", "1", (), lambda s: P(n=int(sys.argv[3])), run)])
    r = pipe.run(S(), Cache(sys.argv[1]), ["slow"])
    print(r["slow"].status, r["slow"].key)
    """
)


def _spawn(tmp_path: Path, n: int) -> subprocess.Popen:
    script = tmp_path / "slow.py"
    script.write_text(SLOW_SCRIPT)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    return subprocess.Popen(
        [sys.executable, str(script), str(tmp_path / "cache"), str(tmp_path / "runs.log"), str(n)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )


def test_two_processes_one_cache(tmp_path: Path) -> None:
    p1 = _spawn(tmp_path, 20)
    time.sleep(0.3)
    p2 = _spawn(tmp_path, 20)
    out1, out2 = p1.communicate(timeout=60)[0].split(), p2.communicate(timeout=60)[0].split()
    assert p1.returncode == 0 and p2.returncode == 0
    assert sorted([out1[0], out2[0]]) == ["cached", "ran"] and out1[1] == out2[1]
    assert (tmp_path / "runs.log").read_text().count("ran") == 1
    art = Cache(tmp_path / "cache").get("slow", out1[1])
    assert art is not None and verify(art) == [] and len(art.manifest["files"]) == 20


def test_kill_9_leaves_no_partial_artifact(tmp_path: Path) -> None:
    p = _spawn(tmp_path, 40)
    tmp_dir = tmp_path / "cache" / "tmp"
    deadline = time.time() + 30
    while time.time() < deadline and not (tmp_dir.exists() and any(tmp_dir.rglob("f3.txt"))):
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    cache = Cache(tmp_path / "cache")
    assert cache.artifacts() == []  # nothing visible
    p2 = _spawn(tmp_path, 40)
    status, key = p2.communicate(timeout=60)[0].split()
    assert status == "ran"
    assert list(tmp_dir.iterdir()) == []  # the dead process's temp dir was cleaned
    assert verify(cache.get("slow", key)) == []


def test_parallel_map_matches_serial(tmp_path: Path) -> None:
    cache = Cache(tmp_path)

    def runner(ctx: StageContext) -> dict:
        vals = ctx.map(_square, list(range(7)))
        (ctx.out_dir / "v.json").write_text(json.dumps(vals))
        return {}

    pipe = Pipeline([Stage("m", "1", (), lambda s: PA(a=s.a), runner)])
    r2 = pipe.run(Subj("s", a=1), cache, ["m"], workers=2)
    r1 = pipe.run(Subj("s", a=2), cache, ["m"], workers=1)
    assert json.loads(r2["m"].artifact.file("v.json").read_text()) == [i * i for i in range(7)]
    assert r1["m"].artifact.file("v.json").read_text() == r2["m"].artifact.file("v.json").read_text()


def _square(x: int) -> int:
    assert mp.current_process() is not None
    return x * x


# ------------------------------------------------------------------------------- manifests and orphans (issue 13)
def _console():
    import io

    from rich.console import Console

    buf = io.StringIO()
    return Console(file=buf, width=400, soft_wrap=True), buf


def test_verify_checks_the_manifest_itself(tmp_path: Path) -> None:
    cache, pipe = Cache(tmp_path), make_pipeline()
    art = pipe.run(Subj("s"), cache, ["b"])["b"].artifact
    mpath = art.path / "manifest.json"
    good = mpath.read_text()
    assert verify(art) == [] and "manifest_sha256" in json.loads(good)
    m = json.loads(good)
    m["params"]["b"] = 3  # valid JSON, still the same files: the params no longer hash to the key
    mpath.write_text(json.dumps(m))
    problems = verify(art)
    assert any("params/inputs changed" in p for p in problems) and any("manifest_sha256" in p for p in problems)
    m = json.loads(good)
    m["created_at"] = "1999-01-01T00:00:00+00:00"  # outside the key: only the checksum sees it
    mpath.write_text(json.dumps(m))
    assert verify(art) == [f"{mpath}: content changed (manifest_sha256 differs)"]
    mpath.write_text(good[: len(good) // 2])
    (problem,) = verify(art)
    assert problem.startswith(f"{mpath}: not valid JSON")
    m = json.loads(good)
    del m["files"]["b.txt"]["size"]  # was a KeyError in verify
    mpath.write_text(json.dumps(m))
    assert verify(art)[0] == f"{mpath}: files.b.txt: expected {{size: int, sha256: 64 hex digits}}"


def test_a_malformed_cached_manifest_is_one_line_and_force_rebuilds(tmp_path: Path) -> None:
    from pipeline.errors import ArtifactError

    cache, pipe = Cache(tmp_path), make_pipeline()
    r = pipe.run(Subj("s"), cache, ["b"])
    mpath = r["a"].artifact.path / "manifest.json"
    m = json.loads(mpath.read_text())
    del m["files"]
    mpath.write_text(json.dumps(m))
    with pytest.raises(ArtifactError, match=r"a/[0-9a-f]+/manifest\.json: files: missing .*--force a") as e:
        pipe.run(Subj("s"), cache, ["b"])
    assert "\n" not in str(e.value)
    again = pipe.run(Subj("s"), cache, ["b"], force=["a"])
    assert again["a"].status == "ran" and verify(again["a"].artifact) == []
    (tmp_path / "refs" / "s" / "a.json").write_text("[]")
    with pytest.raises(ArtifactError, match=r"refs/s/a\.json: key: missing"):
        cache.refs()


def test_inspect_verify_reports_a_deleted_manifest_and_dangling_refs(tmp_path: Path) -> None:
    from commands.inspect import inspect_command

    cache, pipe = Cache(tmp_path), make_pipeline()
    r = pipe.run(Subj("s"), cache, ["c"])
    con, buf = _console()
    assert inspect_command(cache, None, True, False, False, con) == 0 and "all intact" in buf.getvalue()
    (r["b"].artifact.path / "manifest.json").unlink()  # the artifact vanishes from the listing...
    con, buf = _console()
    assert inspect_command(cache, None, True, False, False, con) == 1  # ...but not from --verify
    out = buf.getvalue()
    assert f"{r['b'].artifact.path}: orphaned artifact folder (no manifest.json)" in out
    assert "refs/s/b.json: refers to b/" in out and "all intact" not in out


def test_inspect_verify_json_lists_cache_problems(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from commands.inspect import inspect_command

    cache, pipe = Cache(tmp_path), make_pipeline()
    r = pipe.run(Subj("s"), cache, ["a"])
    (r["a"].artifact.path / "manifest.json").unlink()
    (tmp_path / "artifacts" / "stray.txt").write_text("x")
    con, _ = _console()
    assert inspect_command(cache, None, True, True, False, con) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["checked"] == 0 and len(report["cache"]) == 3  # the orphan, the stray file, the dangling ref


def test_inspect_when_every_parquet_file_is_unreadable(tmp_path: Path) -> None:
    from commands.inspect import inspect_command

    def run_pq(ctx: StageContext) -> dict:
        (ctx.out_dir / "t.parquet").write_bytes(b"PAR1 not parquet at all")
        return {}

    cache = Cache(tmp_path)
    pipe = Pipeline([Stage("p", "1", (), lambda s: PA(a=s.a), run_pq)])
    key = pipe.run(Subj("s"), cache, ["p"])["p"].key
    con, buf = _console()
    assert inspect_command(cache, key[:12], False, False, False, con) == 0  # was StopIteration
    assert "t.parquet: unreadable Parquet" in buf.getvalue()
