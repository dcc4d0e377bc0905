"""The cache over time: `status` (what is stale and why), `gc` (reachability, atomic removal beside other processes),
lineage in `inspect`, and `export` (a dataset folder read by pyarrow, DuckDB, sha256sum and HF `datasets`)."""

from __future__ import annotations

import contextlib
import glob
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest
import yaml
from conftest import SMALL_MANIFEST, make_cache
from pydantic import BaseModel

from commands.export import CHECKSUMS, export_subject
from commands.status import collect
from pipeline.dag import PIPELINE
from pipeline.engine.cache import Cache, Pipeline, Stage, StageContext, verify
from pipeline.engine.lifecycle import (
    MISSING,
    index,
    lineage,
    param_changes,
    plan_gc,
    remove_artifact,
    run_gc,
    subject_status,
)
from pipeline.errors import ArtifactError, FreeclothError, ManifestError
from pipeline.stages.cutmap import CutmapParams
from pipeline.subject import load_subject

ROOT = Path(__file__).resolve().parents[1]


def _cli(args: list[str], cache: Path, manifests: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, FREECLOTH_CACHE=str(cache), FREECLOTH_MANIFESTS=str(manifests), COLUMNS="250")
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True, env=env)


@contextlib.contextmanager
def _env(**values: str):
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file())


def _copy_cache(demo_pipeline: dict, root: Path) -> Cache:
    """A private cache holding copies of the demo subject's six artifacts (so gc and tampering stay local)."""
    cache = make_cache(root)
    for r in demo_pipeline["results"].values():
        shutil.copytree(r.artifact.path, cache.path(r.stage, r.key))
        cache.set_ref(demo_pipeline["subject"].id, r.stage, r.key)
    return cache


def _write_manifest(directory: Path, vote_radius: float | None = None) -> Path:
    p = directory / "test-skirt.yaml"
    extra = f"  cutmap: {{vote_radius: {vote_radius}}}\n" if vote_radius is not None else ""
    p.write_text(SMALL_MANIFEST.format(id="test-skirt", garment="skirt") + extra)
    return p


# ---------------------------------------------------------------------------------------------------- status
def test_param_changes_names_each_leaf_old_to_new() -> None:
    old = {"a": 1, "n": {"x": 0.5, "y": [1, 2], "gone": True}, "seq": [{"f": 1}, {"f": 5}], "same": "s"}
    new = {"a": 1, "n": {"x": 0.7, "y": [1, 2, 3], "added": "z"}, "seq": [{"f": 1}, {"f": 6}], "same": "s"}
    got = {(c.what, json.dumps(c.old), json.dumps(c.new)) for c in param_changes(old, new)}
    assert got == {
        ("n.x", "0.5", "0.7"),
        ("n.y", "[1, 2]", "[1, 2, 3]"),  # lists of different length: the whole value
        ("n.gone", "true", json.dumps(MISSING)),
        ("n.added", json.dumps(MISSING), '"z"'),
        ("seq[1].f", "5", "6"),
    }
    assert param_changes(old, old) == []
    assert str(param_changes({"k": "geometric"}, {"k": "sam"})[0]) == "k: geometric → sam"


def _train_run(cache: Cache, manifest: Path, tmp: Path) -> Path:
    """A real (1-epoch, tiny) training run through the train command; its run dir lands in <cache>/runs/."""
    from commands.train import train_command

    subject = load_subject(manifest)
    cfg = tmp / "train.yaml"
    cfg.write_text("batch_size: 3\ncheckpoint_every: 0\nnum_workers: 0\n")

    def run_dag(_ref: str, targets: list[str]) -> dict:
        return {"subject": subject, "results": PIPELINE.run(subject, cache, targets)}

    res = train_command(
        subject="test-skirt", preset="tiny", config=cfg, epochs=1, device="cpu", cache=cache, run_dag=run_dag
    )
    return Path(res.run_dir)


def test_status_gc_and_lineage_after_a_parameter_change(demo_pipeline, tmp_path: Path) -> None:
    """Build, train on the shards, change a cut-map parameter twice, gc: the superseded artifacts go, the current
    plan's and the run's stay intact, stale temp dirs go; status explains the staleness old → new."""
    manifests = tmp_path / "m"
    manifests.mkdir()
    mpath = _write_manifest(manifests)
    cache = _copy_cache(demo_pipeline, tmp_path / "c")
    p0 = demo_pipeline["results"]
    with _env(FREECLOTH_MANIFESTS=str(manifests)):
        assert [(s["stage"], s["state"]) for s in collect(cache, None)] == [(n, "cached") for n in PIPELINE.stages]
    run = _train_run(cache, mpath, tmp_path)

    _write_manifest(manifests, vote_radius=0.02)
    s1 = load_subject(mpath)
    plan1 = {p.stage.name: p.key for p in PIPELINE.plan(s1, ["shards"])}
    r = _cli(["status", "test-skirt", "--json"], cache.root, manifests)
    assert r.returncode == 1
    rows = {row["stage"]: row for row in json.loads(r.stdout)["stages"]}
    assert {n: row["state"] for n, row in rows.items()} == {
        **{n: "cached" for n in ("body", "frames", "render", "segment")},
        "cutmap": "stale",
        "shards": "stale",
    }
    assert rows["cutmap"]["stale_key"] == p0["cutmap"].key and rows["cutmap"]["key"] == plan1["cutmap"]
    why = [(w["what"], w["old"], w["new"]) for w in rows["cutmap"]["why"]]
    assert why == [("cutmap.vote_radius", CutmapParams().vote_radius, 0.02)]
    why = [(w["what"], w["old"], w["new"]) for w in rows["shards"]["why"]]
    assert why == [("input cutmap", p0["cutmap"].key[:12], plan1["cutmap"][:12])]
    r = _cli(["status"], cache.root, manifests)
    assert r.returncode == 1 and f"cutmap.vote_radius: {CutmapParams().vote_radius} → 0.02" in r.stdout

    r1 = PIPELINE.run(s1, cache, ["shards"])
    _write_manifest(manifests, vote_radius=0.03)
    r2 = PIPELINE.run(load_subject(mpath), cache, ["shards"])
    assert r2["cutmap"].status == "ran" and r2["body"].status == "cached"
    superseded = {(s, r1[s].key) for s in ("cutmap", "shards")}
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale_tmp = cache.root / "tmp" / f"frames-{dead.pid}-0badc0de"
    stale_tmp.mkdir()
    (stale_tmp / "0000.npz").write_bytes(b"x" * 1000)
    live_tmp = cache.root / "tmp" / f"frames-{os.getpid()}-0000beef"
    live_tmp.mkdir()

    r = _cli(["gc", "--dry-run", "--json"], cache.root, manifests)
    assert r.returncode == 0, r.stderr
    dry = json.loads(r.stdout)
    assert {(a["stage"], a["key"]) for a in dry["artifacts"]} == superseded
    assert [a["stage"] for a in dry["artifacts"]] == ["shards", "cutmap"]  # downstream first
    expected = sum(_size(cache.path(s, k)) for s, k in superseded) + 1000
    assert dry["freeable"] == expected and dry["freed"] == 0
    assert all(cache.path(s, k).is_dir() for s, k in superseded) and stale_tmp.is_dir()

    r = _cli(["gc", "--json"], cache.root, manifests)
    assert r.returncode == 0, r.stderr
    done = json.loads(r.stdout)
    print(f"gc freed {done['freed'] / 1e6:.2f} MB ({len(done['artifacts'])} artifacts + 1 stale temp dir)")
    assert done["freed"] == expected and all(a["removed"] for a in done["artifacts"])
    assert not any(cache.path(s, k).exists() for s, k in superseded)
    assert not stale_tmp.exists() and live_tmp.is_dir()
    for res in (p0, r2):  # the run's shards (and what they were built from), and the current plan: intact
        for st in res.values():
            art = cache.get(st.stage, st.key)
            assert art is not None and verify(art) == [], (st.stage, st.key)
    assert {a.key for a in cache.artifacts()} == {
        st.key for res in (p0, r2) for st in res.values()
    }  # what inspect lists
    assert _cli(["status"], cache.root, manifests).returncode == 0
    assert plan_gc(cache, PIPELINE, [(mpath, load_subject(mpath))]).remove == []

    # lineage both ways, against the manifests read directly
    lin = lineage(cache, p0["shards"].key)
    assert {n["stage"]: n["key"] for n in lin["built_from"]} == {s: p0[s].key for s in ("body", "frames", "cutmap")}
    assert lin["used_by"] == [{"run": run.name, "path": str(run)}]
    children = {n["key"] for n in lineage(cache, p0["body"].key)["used_by"]}
    direct = set()
    for m in cache.root.glob("artifacts/*/*/manifest.json"):
        if p0["body"].key in {v["key"] for v in json.loads(m.read_text())["inputs"].values()}:
            direct.add(m.parent.name)
    assert children == direct and r2["cutmap"].key in children and p0["cutmap"].key in children
    r = _cli(["inspect", p0["cutmap"].key[:16]], cache.root, manifests)
    assert r.returncode == 0 and "used by" in r.stdout and f"run {run.name}" in r.stdout


# ----------------------------------------------------------------------------------------------- gc, toy DAG
@dataclass
class Subj:
    id: str
    a: int = 1


class PA(BaseModel):
    a: int


CALLS: list[str] = []
CLAIMED: list[bool] = []


def run_a(ctx: StageContext) -> dict:
    CALLS.append("a")
    (ctx.out_dir / "a.txt").write_text(str(ctx.params.a))
    return {}


def run_b(ctx: StageContext) -> dict:
    CALLS.append("b")
    with ctx.cache.try_claim(ctx.inputs["a"].key) as claimed:  # the running DAG must hold its input 'in use'
        CLAIMED.append(claimed)
    (ctx.out_dir / "b.txt").write_text(ctx.inputs["a"].file("a.txt").read_text() + "!")
    return {}


def toy() -> Pipeline:
    return Pipeline(
        [
            Stage("a", "1", (), lambda s: PA(a=s.a), run_a, outputs=("a.txt",)),
            Stage("b", "1", ("a",), lambda s: PA(a=0), run_b, outputs=("b.txt",)),
        ]
    )


HOLD = """
import sys
from pipeline.engine.cache import Cache
c = Cache(sys.argv[1])
with (c.reading if sys.argv[3] == "read" else c.lock)(sys.argv[2]):
    print("held", flush=True)
    sys.stdin.read()
"""


@contextlib.contextmanager
def _held_elsewhere(cache: Cache, key: str, how: str):
    p = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(cache.root), key, how],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert p.stdout is not None and p.stdout.readline().strip() == "held"
        yield
    finally:
        assert p.stdin is not None
        p.stdin.close()
        p.wait(timeout=30)


def test_gc_leaves_what_another_process_reads_or_builds(tmp_path: Path) -> None:
    cache, pipe = Cache(tmp_path / "c"), toy()
    old = pipe.run(Subj("s", a=1), cache, ["b"])
    new = pipe.run(Subj("s", a=2), cache, ["b"])
    subjects = [(tmp_path / "s.yaml", Subj("s", a=2))]
    plan = plan_gc(cache, pipe, subjects)
    assert [v.entry.key for v in plan.remove] == [old["b"].key, old["a"].key]
    for how in ("read", "build"):
        with _held_elsewhere(cache, old["b"].key, how):
            res = run_gc(cache, plan_gc(cache, pipe, subjects))
        assert [v.entry.key for v in res.in_use] == [old["b"].key], how
        assert verify(cache.get("b", old["b"].key)) == []  # untouched, whole
    assert cache.get("a", old["a"].key) is None  # nobody held it: removed on the first pass
    res = run_gc(cache, plan_gc(cache, pipe, subjects))
    assert [v.entry.key for v in res.removed] == [old["b"].key] and cache.get("b", old["b"].key) is None
    assert all(verify(r.artifact) == [] for r in new.values())
    assert list((cache.root / "tmp").iterdir()) == []  # the renamed-away directories are gone too


def test_a_run_holds_its_artifacts_and_rebuilds_one_removed_meanwhile(tmp_path: Path) -> None:
    class RacingCache(Cache):
        """gc removes stage a's fresh artifact between its build and the run's claim of it."""

        raced = False

        @contextlib.contextmanager
        def reading(self, key: str):
            if not self.raced and self.get("a", key) is not None:
                self.raced = True
                assert remove_artifact(self, index(self)[key])
            with super().reading(key):
                yield

    cache, pipe = RacingCache(tmp_path / "c"), toy()
    CALLS.clear()
    CLAIMED.clear()
    res = pipe.run(Subj("s"), cache, ["b"])
    assert CALLS == ["a", "a", "b"] and CLAIMED == [False]
    assert all(verify(r.artifact) == [] for r in res.values())
    with cache.try_claim(res["a"].key) as claimed:  # released when the run returned
        assert claimed


def test_status_compares_with_what_the_last_run_used(tmp_path: Path) -> None:
    """Stale 'why' is against the artifact the subject's last run used (its ref), not merely the newest one."""
    cache, pipe = Cache(tmp_path / "c"), toy()
    first = pipe.run(Subj("s", a=1), cache, ["b"])
    pipe.run(Subj("s", a=2), cache, ["b"])
    pipe.run(Subj("s", a=1), cache, ["b"])  # back to a=1: all cached, the refs point at it again
    rows = {st.stage: st for st in subject_status(pipe, cache, Subj("s", a=5), index(cache))}
    assert rows["a"].state == "stale" and rows["a"].old_key == first["a"].key
    assert [(c.what, c.old, c.new) for c in rows["a"].why] == [("a", 1, 5)]
    assert rows["b"].old_key == first["b"].key and [c.what for c in rows["b"].why] == ["input a"]
    assert [st.state for st in subject_status(pipe, cache, Subj("s", a=2), index(cache))] == ["cached", "cached"]
    assert [st.state for st in subject_status(pipe, cache, Subj("u", a=2), index(cache))] == ["cached", "cached"]
    assert [st.state for st in subject_status(pipe, cache, Subj("u", a=9), index(cache))] == ["missing", "missing"]


def test_gc_keep_broken_manifests_unknown_subjects_and_runs(tmp_path: Path) -> None:
    cache, pipe = Cache(tmp_path / "c"), toy()
    old = pipe.run(Subj("s", a=1), cache, ["b"])
    pipe.run(Subj("s", a=2), cache, ["b"])
    orphan = pipe.run(Subj("t", a=7), cache, ["b"])
    subjects = [(tmp_path / "s.yaml", Subj("s", a=2))]
    with pytest.raises(FreeclothError, match="--keep: no subject nobody"):
        plan_gc(cache, pipe, subjects, keep=["nobody"])
    plan = plan_gc(cache, pipe, subjects)
    reasons = {v.entry.key: v.reason for v in plan.remove}
    assert reasons[orphan["a"].key] == "no manifest for subject 't'"
    assert reasons[old["a"].key] == "superseded: not in s's current plan"
    kept = plan_gc(cache, pipe, subjects, keep=["t"])
    assert {v.entry.key for v in kept.remove} == {old["a"].key, old["b"].key}
    broken = plan_gc(cache, pipe, [(tmp_path / "s.yaml", ManifestError("s.yaml: frames: bad"))])
    assert {v.entry.subject for v in broken.remove} == {"t"} and "s.yaml" in broken.warnings[0]
    run = cache.root / "runs" / "s-tiny"
    run.mkdir(parents=True)
    (run / "last.pt").write_bytes(b"")
    with pytest.raises(FreeclothError, match=r"config\.json: missing"):
        plan_gc(cache, pipe, subjects)
    (run / "config.json").write_text(json.dumps({"shards": str(cache.path("b", orphan["b"].key))}))
    plan = plan_gc(cache, pipe, subjects)
    assert {v.entry.key for v in plan.remove} == {old["a"].key, old["b"].key}  # the run keeps t's b and its a
    run_gc(cache, plan)
    assert cache.refs()["t"] == {"a": orphan["a"].key, "b": orphan["b"].key}
    shutil.rmtree(run)
    run_gc(cache, plan_gc(cache, pipe, subjects))
    assert "t" not in cache.refs()  # the refs of removed artifacts are dropped, so `inspect t` does not dangle


# ------------------------------------------------------------------------------------------------------ export
@pytest.fixture(scope="module")
def exported(demo_pipeline, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "test-skirt"
    export_subject(demo_pipeline["cache"], demo_pipeline["subject"], out)
    return out


def _card(out: Path) -> tuple[dict, str]:
    text = (out / "README.md").read_text()
    _, header, body = text.split("---\n", 2)
    return yaml.safe_load(header), body


def test_export_is_complete_checksummed_and_reproducible(demo_pipeline, exported: Path, tmp_path: Path) -> None:
    files = {p.relative_to(exported).as_posix() for p in exported.rglob("*") if p.is_file()}
    shards = demo_pipeline["results"]["shards"].artifact
    assert set(shards.manifest["files"]) <= files
    assert {"subject.npz", "cutmap/cutmap.npz", "cutmap/cutmap.png", "manifest/test-skirt.yaml"} <= files
    listed = [line.split("  ", 1)[1] for line in (exported / CHECKSUMS).read_text().splitlines()]
    assert sorted(listed) == sorted(files - {CHECKSUMS})
    if shutil.which("sha256sum"):
        r = subprocess.run(["sha256sum", "--quiet", "-c", CHECKSUMS], cwd=exported, capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr
    # the manifest in the folder plans the same artifacts; provenance names them
    plan = {
        p.stage.name: p.key for p in PIPELINE.plan(load_subject(exported / "manifest" / "test-skirt.yaml"), ["shards"])
    }
    assert plan == {n: r.key for n, r in demo_pipeline["results"].items()}
    assert json.loads((exported / "provenance" / "shards.json").read_text())["key"] == shards.key
    again = export_subject(demo_pipeline["cache"], demo_pipeline["subject"], tmp_path / "again")
    assert (again.path / CHECKSUMS).read_bytes() == (exported / CHECKSUMS).read_bytes()
    assert (again.path / "README.md").read_bytes() == (exported / "README.md").read_bytes()


def test_export_reads_in_pyarrow_and_duckdb(demo_pipeline, exported: Path) -> None:
    import duckdb

    art = demo_pipeline["results"]["shards"].artifact.path
    rows = demo_pipeline["results"]["shards"].artifact.manifest["stats"]["rows"]
    con = duckdb.connect()
    for split, counts in rows.items():
        n = con.execute(f"SELECT count(*) FROM '{exported}/{split}/frames.parquet'").fetchone()[0]
        assert n == counts["frames"]
        for t in ("body", "verts", "scan"):
            got = ds.dataset(sorted(glob.glob(f"{exported}/{split}/{t}-*.parquet"))).to_table()
            ref = pa.concat_tables([pq.read_table(p) for p in sorted((art / split).glob(f"{t}-*.parquet"))])
            assert got.num_rows == counts[t] and got.equals(ref), (split, t)
            assert con.execute(f"SELECT count(*) FROM '{exported}/{split}/{t}-*.parquet'").fetchone()[0] == counts[t]
    q = f"SELECT frame, avg(xyz_2) AS z, count(*) FROM '{exported}/test/scan-*.parquet' GROUP BY frame ORDER BY frame"
    got = np.asarray(con.execute(q).fetchall(), np.float64)
    t = pa.concat_tables([pq.read_table(p) for p in sorted((art / "test").glob("scan-*.parquet"))])
    frame = t["frame"].to_numpy()
    z = t["xyz_2"].to_numpy()
    ref = [(f, z[frame == f].astype(np.float64).mean(), (frame == f).sum()) for f in np.unique(frame)]
    np.testing.assert_allclose(got, np.asarray(ref), rtol=1e-6)


def test_dataset_card_documents_every_table_column_array_and_split(demo_pipeline, exported: Path) -> None:
    header, body = _card(exported)
    assert header["license"] == "apache-2.0" and "CC0-1.0" in body and "Apache-2.0" in body
    parquet = {p.relative_to(exported).as_posix() for p in exported.rglob("*.parquet")}
    covered: list[str] = []
    for cfg in header["configs"]:
        for df in cfg["data_files"]:
            covered += [Path(p).relative_to(exported).as_posix() for p in glob.glob(str(exported / df["path"]))]
    assert sorted(covered) == sorted(parquet)  # every file in exactly one (config, split)
    doc_rows = {line.split(" | ")[0].strip("| ") for line in body.splitlines() if line.startswith("| ")}
    meaning = {line.split(" | ")[0].strip("| "): line.rstrip(" |").split(" | ")[-1] for line in body.splitlines()}
    for p in parquet:
        for name in pq.read_schema(exported / p).names:
            assert name in doc_rows and meaning[name], (p, name)
    for rel in ("subject.npz", "cutmap/cutmap.npz"):
        with np.load(exported / rel) as z:
            for k in z.files:
                assert k in doc_rows and meaning[k], (rel, k)
    for split, counts in demo_pipeline["results"]["shards"].artifact.manifest["stats"]["rows"].items():
        assert (
            f"| {split} | {counts['frames']:,} | {counts['body']:,} | {counts['verts']:,} | {counts['scan']:,} |"
            in body
        )
    assert "Z up" in body and "metres" in body


def test_export_loads_with_hf_datasets(demo_pipeline, exported: Path, tmp_path: Path) -> None:
    if importlib.util.find_spec("datasets") is None:
        pytest.skip("Hugging Face `datasets` is not installed")
    code = (
        "import json, sys, datasets\n"
        "d = datasets.load_dataset(sys.argv[1], 'scan')\n"
        "print(json.dumps({s: d[s].num_rows for s in d} | {'first': d['test'][0]}))\n"
    )
    env = dict(os.environ, HF_HOME=str(tmp_path / "hf"), HF_DATASETS_OFFLINE="1", HF_HUB_OFFLINE="1")
    r = subprocess.run([sys.executable, "-c", code, str(exported)], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    rows = demo_pipeline["results"]["shards"].artifact.manifest["stats"]["rows"]
    assert got["train"] == rows["train"]["scan"] and got["test"] == rows["test"]["scan"]
    first = pq.read_table(sorted((exported / "test").glob("scan-*.parquet"))[0]).slice(0, 1).to_pylist()[0]
    assert got["first"]["frame"] == first["frame"] and got["first"]["label"] == first["label"]
    xyz = [f"xyz_{k}" for k in range(3)]  # shard schema 3: one column per component
    np.testing.assert_allclose([got["first"][c] for c in xyz], [first[c] for c in xyz], rtol=1e-7)


def test_export_refuses_a_busy_folder_and_a_tampered_artifact(demo_pipeline, exported: Path, tmp_path: Path) -> None:
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    r = _cli(["export", "test-skirt", str(busy)], demo_pipeline["cache"].root, demo_pipeline["manifest"].parent)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.strip() == (
        f"error: {busy}: not a freecloth export (no .freecloth-export.json); it holds notes.txt: freecloth replaces "
        "only its own export (choose another DIR)"
    )
    with pytest.raises(FreeclothError, match="not a freecloth export"):
        export_subject(demo_pipeline["cache"], demo_pipeline["subject"], busy, force=True)
    assert (busy / "notes.txt").read_text() == "mine"
    cache = _copy_cache(demo_pipeline, tmp_path / "c")
    png = cache.path("cutmap", demo_pipeline["results"]["cutmap"].key) / "cutmap.png"
    data = bytearray(png.read_bytes())
    data[200] ^= 0xFF
    png.write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match=r"cutmap\.png: content changed"):
        export_subject(cache, demo_pipeline["subject"], tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["busy", "c"]  # no folder, no temp folder left
