"""What a command trusts in the cache (issue 24): every cached hit checks its files' sizes and Parquet / npz / PNG
footers (a damaged shard is one line saying how to rebuild it, never "every stage was cached"); a read-only cache
serves read-only work (export, train --dry-run, view) and says it is read-only when something must be built."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import make_cache

from pipeline.engine.cache import structure_problem

ROOT = Path(__file__).resolve().parents[1]


def _copy(demo_pipeline, root: Path) -> Path:
    cache = make_cache(root)
    for r in demo_pipeline["results"].values():
        shutil.copytree(r.artifact.path, cache.path(r.stage, r.key))
    return root


def _cli(args: list[str], cache: Path, manifests: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, FREECLOTH_CACHE=str(cache), FREECLOTH_MANIFESTS=str(manifests), COLUMNS="250")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), "-q", *args], capture_output=True, text=True, env=env)


def test_structure_problem_reads_sizes_and_footers(demo_pipeline, tmp_path: Path) -> None:
    shards = demo_pipeline["results"]["shards"].artifact
    files = shards.manifest["files"]
    for rel in [*[r for r in files if r.endswith((".parquet", ".npz"))][:3], "subject.json"]:
        p = tmp_path / rel.replace("/", "_")
        shutil.copyfile(shards.path / rel, p)
        size = int(files[rel]["size"])
        assert structure_problem(p, size) is None
        assert structure_problem(p, size + 1) == f"{size} bytes, built with {size + 1}"
        data = bytearray(p.read_bytes())
        data[-1] ^= 0xFF  # the same size, the footer's magic / the zip's end record gone
        data[-22:-18] = b"\0\0\0\0" if rel.endswith(".npz") else data[-22:-18]
        p.write_bytes(bytes(data))
        want = {".parquet": "no Parquet footer", ".npz": "no zip end record", ".json": None}[p.suffix]
        assert structure_problem(p, size) == want, rel
    assert structure_problem(tmp_path / "gone.parquet", 10) == "missing"


@pytest.mark.parametrize("damage", ["empty", "footer"])
def test_a_damaged_shard_is_one_line_naming_the_recovery(demo_pipeline, tmp_path: Path, damage: str) -> None:
    cache = _copy(demo_pipeline, tmp_path / "c")
    manifests = demo_pipeline["manifest"].parent
    shards = demo_pipeline["results"]["shards"]
    body = sorted((cache / "artifacts" / "shards" / shards.key).glob("train/body-*.parquet"))[0]
    if damage == "empty":  # train reads only the scan table: this used to go unnoticed
        body.write_bytes(b"")
    else:
        data = bytearray(body.read_bytes())
        data[-3] ^= 0x01
        body.write_bytes(bytes(data))
    fix = "freecloth preprocess subject test-skirt --force shards"
    for args in (["preprocess", "subject", "test-skirt"], ["train", "test-skirt", "--dry-run", "--device", "cpu"]):
        r = _cli(args, cache, manifests)
        assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
        assert r.stderr.strip().splitlines() == [r.stderr.strip()]
        assert str(body) in r.stderr and "damaged" in r.stderr and fix in r.stderr
        assert "every stage was cached" not in r.stdout
    r = _cli(fix.split()[1:], cache, manifests)
    assert r.returncode == 0, r.stderr[-2000:]
    r = _cli(["preprocess", "subject", "test-skirt"], cache, manifests)
    assert r.returncode == 0 and "every stage was cached" in r.stdout


def _unshare_ok() -> bool:
    if shutil.which("unshare") is None or shutil.which("mount") is None:
        return False
    r = subprocess.run(["unshare", "-m", "true"], capture_output=True)
    return r.returncode == 0


@pytest.mark.skipif(not _unshare_ok(), reason="needs unshare -m and mount (a read-only bind mount)")
def test_read_only_cache_serves_read_only_work(demo_pipeline, tmp_path: Path) -> None:
    cache = _copy(demo_pipeline, tmp_path / "c")
    manifests = demo_pipeline["manifest"].parent
    env = f"FREECLOTH_CACHE={cache} FREECLOTH_MANIFESTS={manifests} PYTHONPATH={ROOT}"
    cli = f"env {env} {sys.executable} {ROOT / 'cli.py'} -q"
    out = tmp_path / "ds"
    script = (
        f"mount --bind {cache} {cache} && mount -o remount,bind,ro {cache} || exit 99\n"
        f"{cli} export test-skirt {out} >/dev/null || exit 1\n"
        f"{cli} train test-skirt --dry-run --device cpu >/dev/null || exit 2\n"
        f"{cli} view test-skirt --export {tmp_path / 'v.html'} --frames 1 >/dev/null || exit 3\n"
        f"{cli} preprocess subject test-skirt --force render\n"
    )
    r = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True)
    if r.returncode == 99:
        pytest.skip(f"no read-only bind mount here: {r.stderr.strip()[:200]}")
    assert r.returncode == 1, r.stderr[-2000:]  # only the build fails, and says why
    assert r.stderr.strip() == (
        f"error: {cache}: the cache is read-only (Read-only file system), so stage render of test-skirt cannot be "
        "built in it; use a writable --cache-dir (or build it where the cache is writable)"
    )
    assert (out / "SHA256SUMS").is_file() and (tmp_path / "v.html").is_file()


def test_train_on_a_shard_damaged_inside_says_how_to_rebuild(tmp_path: Path, tmp_path_factory, body_model) -> None:
    """Damage the footer check cannot see (a flipped byte inside a scan page, same size): training finds it by the
    column checksum and the line says how to rebuild the shards."""
    from test_freecloth_model import session_synthetic_shards
    from test_user_files import _fake_dag

    from commands.train import train_command
    from pipeline.errors import ArtifactError

    src = session_synthetic_shards(tmp_path_factory, body_model)
    shards = tmp_path / "shards"
    shutil.copytree(src, shards)
    scan = sorted(shards.glob("train/scan-*.parquet"))[0]
    data = bytearray(scan.read_bytes())
    data[len(data) // 3] ^= 0xFF
    scan.write_bytes(bytes(data))
    conf = tmp_path / "c.yaml"
    conf.write_text("batch_size: 3\ncheckpoint_every: 0\nnum_workers: 0\n")
    with pytest.raises(ArtifactError) as e:
        train_command(subject="subj", preset="tiny", config=conf, epochs=1, device="cpu", run_dir=tmp_path / "run",
                      run_dag=_fake_dag(shards))  # fmt: skip
    msg = str(e.value)
    assert str(scan) in msg and msg.endswith("rebuild the shards: freecloth preprocess subject subj --force shards")
    assert not (tmp_path / "run").exists()
