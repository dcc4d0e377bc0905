"""freecloth never touches a user's files (issue 24): an export replaces only an export it wrote (its marker lists every
file with size and hash), a training run only the run files its marker lists; interrupted exports and failed runs
leave nothing behind that the next command or gc does not remove."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from test_freecloth_model import session_synthetic_shards

from commands.export import CHECKSUMS, MARKER, clean_leftovers, export_subject
from commands.train import RUN_MARKER, train_command
from model.train.checkpoints import CHECKPOINT
from pipeline.engine.lifecycle import plan_gc, run_gc
from pipeline.errors import FreeclothError

ROOT = Path(__file__).resolve().parents[1]
USER_BYTES = {"thesis.txt": b"chapter 1\n" * 100, "ubuntu.iso": os.urandom(4096), "mine/analysis.py": b"print(1)\n"}


def _put(root: Path, files: dict[str, bytes]) -> None:
    for rel, data in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)


def _still_there(root: Path, files: dict[str, bytes]) -> None:
    for rel, data in files.items():
        assert (root / rel).read_bytes() == data, rel


def _cli(args: list[str], cache: Path, manifests: Path, **kw: Any) -> subprocess.CompletedProcess:
    env = dict(os.environ, FREECLOTH_CACHE=str(cache), FREECLOTH_MANIFESTS=str(manifests), COLUMNS="250")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True, env=env, **kw)


# ------------------------------------------------------------------------------------------------------ export
@pytest.fixture(scope="module")
def export_args(demo_pipeline) -> tuple[Any, Any]:
    return demo_pipeline["cache"], demo_pipeline["subject"]


def test_export_force_never_removes_a_users_files(export_args, demo_pipeline, tmp_path: Path) -> None:
    """The issue's case: DIR holds SHA256SUMS (a user's, listing the iso), ubuntu.iso and thesis.txt."""
    cache, subject = export_args
    out = tmp_path / "DIR"
    iso = USER_BYTES["ubuntu.iso"]
    files = {"thesis.txt": USER_BYTES["thesis.txt"], "ubuntu.iso": iso}
    files[CHECKSUMS] = f"{__import__('hashlib').sha256(iso).hexdigest()}  ubuntu.iso\n".encode()
    _put(out, files)
    with pytest.raises(FreeclothError, match=r"not a freecloth export \(no \.freecloth-export\.json\)"):
        export_subject(cache, subject, out, force=True)
    _still_there(out, files)
    r = _cli(["export", subject.id, str(out), "--force"], cache.root, demo_pipeline["manifest"].parent)
    assert r.returncode == 1 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "SHA256SUMS" in r.stderr and "thesis.txt" in r.stderr and "ubuntu.iso" in r.stderr
    _still_there(out, files)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["DIR"]  # no temp folder beside it


def test_reexport_keeps_files_added_to_an_earlier_export(export_args, tmp_path: Path) -> None:
    cache, subject = export_args
    out = tmp_path / "ds"
    export_subject(cache, subject, out)
    before = {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    mine = {"notes.txt": b"my notes\n", "mine/analysis.py": USER_BYTES["mine/analysis.py"]}
    _put(out, mine)
    with pytest.raises(FreeclothError, match=r"did not write: mine/analysis\.py, notes\.txt"):
        export_subject(cache, subject, out, force=True)
    _still_there(out, {**before, **mine})
    # a file of the export the user edited is theirs now too
    for rel in mine:
        (out / rel).unlink()
    (out / "mine").rmdir()
    (out / "README.md").write_text("my own card\n")
    with pytest.raises(FreeclothError, match=r"changed since freecloth wrote them: README\.md"):
        export_subject(cache, subject, out, force=True)
    assert (out / "README.md").read_text() == "my own card\n"
    # an untouched export is replaced with --force only, and comes back identical
    (out / "README.md").write_bytes(before["README.md"])
    with pytest.raises(FreeclothError, match=r"holds an earlier export of test-skirt \(pass --force"):
        export_subject(cache, subject, out)
    export_subject(cache, subject, out, force=True)
    assert {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    marker = json.loads((out / MARKER).read_text())
    assert marker["subject"] == subject.id and set(marker["files"]) == set(before) - {MARKER, CHECKSUMS}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_export_refuses_a_file_a_link_and_a_folder_holding_a_link(export_args, tmp_path: Path) -> None:
    cache, subject = export_args
    f = tmp_path / "file"
    f.write_bytes(b"data")
    with pytest.raises(FreeclothError, match="exists and is not a folder"):
        export_subject(cache, subject, f, force=True)
    assert f.read_bytes() == b"data"
    out = tmp_path / "ds"
    export_subject(cache, subject, out)
    (out / "link").symlink_to(f)
    with pytest.raises(FreeclothError, match="did not write: link"):
        export_subject(cache, subject, out, force=True)
    assert (out / "link").is_symlink() and f.read_bytes() == b"data"


def test_killed_export_leaves_a_temp_folder_that_the_next_export_and_gc_remove(
    export_args, demo_pipeline, tmp_path: Path
) -> None:
    """kill -9 in the middle of the copy: the hidden temp folder is removed by the next export of the same folder,
    and (another folder) by gc, through the record the export keeps in the cache's tmp/."""
    from conftest import make_cache

    from pipeline.dag import PIPELINE

    subject = export_args[1]
    cache = make_cache(tmp_path / "cache")  # a private copy: gc here must not touch the session's cache
    for r in demo_pipeline["results"].values():
        shutil.copytree(r.artifact.path, cache.path(r.stage, r.key))
    manifests = demo_pipeline["manifest"].parent
    tmp_path = tmp_path / "exports"
    tmp_path.mkdir()
    code = (
        "import sys, time, commands.export as e\n"
        "orig = e._copy_hashed\n"
        "def slow(*a):\n"
        "    r = orig(*a); print('copied', flush=True); time.sleep(60); return r\n"
        "e._copy_hashed = slow\n"
        "from pipeline.engine.cache import Cache\n"
        "from pipeline.subject import find_subject\n"
        "e.export_subject(Cache(sys.argv[1]), find_subject(sys.argv[2]), sys.argv[3])\n"
    )
    env = dict(os.environ, FREECLOTH_MANIFESTS=str(manifests), PYTHONPATH=str(ROOT))
    for name in ("a", "b"):
        out = tmp_path / name
        args = [sys.executable, "-c", code, str(cache.root), subject.id, str(out)]
        p = subprocess.Popen(args, stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        assert p.stdout is not None and p.stdout.readline().strip() == "copied"
        p.send_signal(signal.SIGKILL)
        p.wait()
    left = sorted(p.name for p in tmp_path.iterdir())
    assert len(left) == 2 and all(n.startswith((".a.tmp-@", ".b.tmp-@")) for n in left), left
    user = tmp_path / ".a.tmp-keep"  # a look-alike that is not ours stays
    _put(user, {"x": b"mine"})
    export_subject(cache, subject, tmp_path / "a")
    assert not any(n.startswith(".a.tmp-@") for n in os.listdir(tmp_path))
    plan = plan_gc(cache, PIPELINE, [(demo_pipeline["manifest"], subject)])
    assert any((p / "outside.json").is_file() for p, _ in plan.tmp)
    run_gc(cache, plan)
    assert sorted(os.listdir(tmp_path)) == [".a.tmp-keep", "a"]
    _still_there(user, {"x": b"mine"})
    assert clean_leftovers(tmp_path / "a") == []


# ------------------------------------------------------------------------------------------------------- train
@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory, body_model: Any) -> Path:
    return session_synthetic_shards(tmp_path_factory, body_model)


def _fake_dag(shards_dir: Path) -> Any:
    def run_dag(subject_id: str, targets: list[str]) -> dict[str, Any]:
        art = SimpleNamespace(path=shards_dir, key="k" * 64)
        return {"subject": SimpleNamespace(id=subject_id), "results": {"shards": SimpleNamespace(artifact=art)}}

    return run_dag


def _train(shards: Path, run: Path, tmp: Path, **kw: Any) -> Any:
    conf = tmp / "c.yaml"
    conf.write_text("batch_size: 3\ncheckpoint_every: 0\nnum_workers: 0\n")
    return train_command(
        subject="s", preset="tiny", config=conf, epochs=1, device="cpu", run_dir=run, run_dag=_fake_dag(shards), **kw
    )


def test_train_never_replaces_a_users_run_files(shards: Path, tmp_path: Path) -> None:
    """The issue's case: --run-dir myproject holding the user's config.json and metrics.jsonl."""
    run = tmp_path / "myproject"
    mine = {"config.json": b'{"lr": 1}\n', "metrics.jsonl": b"my numbers\n", "code.py": b"x = 1\n"}
    _put(run, mine)
    with pytest.raises(FreeclothError, match=r"config\.json, metrics\.jsonl not written by freecloth"):
        _train(shards, run, tmp_path)
    _still_there(run, mine)
    assert sorted(os.listdir(run)) == sorted(mine)  # not even a marker was written
    # other files of the user's are left as they are and the run goes beside them
    (run / "config.json").unlink()
    (run / "metrics.jsonl").unlink()
    _train(shards, run, tmp_path)
    assert (run / CHECKPOINT).is_file() and (run / RUN_MARKER).is_file()
    _still_there(run, {"code.py": mine["code.py"]})
    # a user's file in place of the checkpoint is refused, by a new run as by a resume, and stays
    (run / CHECKPOINT).write_bytes(b"my weights")
    with pytest.raises(FreeclothError, match=r"last\.pt"):
        _train(shards, run, tmp_path, resume=True)
    with pytest.raises(FreeclothError, match=r"last\.pt"):
        _train(shards, run, tmp_path)
    assert (run / CHECKPOINT).read_bytes() == b"my weights"


def test_a_run_from_before_markers_resumes(shards: Path, tmp_path: Path) -> None:
    run = tmp_path / "old"
    _train(shards, run, tmp_path)
    (run / RUN_MARKER).unlink()
    res = train_command(subject="s", preset="tiny", epochs=2, device="cpu", run_dir=run, resume=True,
                        run_dag=_fake_dag(shards))  # fmt: skip
    assert res.epoch == 2 and (run / RUN_MARKER).is_file()


def test_failed_train_leaves_no_empty_run_dir(shards: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken-shards"
    shutil.copytree(shards, broken)
    for p in broken.glob("train/*.parquet"):
        p.unlink()
    run = tmp_path / "runs" / "new"
    with pytest.raises(FreeclothError):
        _train(broken, run, tmp_path)
    assert not run.exists()
    keep = tmp_path / "existing"
    _put(keep, {"code.py": b"x\n"})
    with pytest.raises(FreeclothError):
        _train(broken, keep, tmp_path)
    assert sorted(os.listdir(keep)) == ["code.py"]  # a folder the user made stays, as it was
