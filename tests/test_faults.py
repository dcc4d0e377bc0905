"""Faults on the real DAG (a small demo subject), not a toy stage: kill -9 inside every stage, two concurrent
`preprocess` runs on one cache, a full disk during a write. After each, the cache holds exactly what a clean run
holds (file hashes; manifests up to their timestamps) and nothing half-written.

The full disk is real where a user + mount namespace can be made (a small tmpfs, `unshare -Urm`); everywhere a
write wrapper raises ENOSPC inside the atomic writer (`pipeline.io`), part-way through a file.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from conftest import make_cache, write_small_manifest

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("body", "frames", "render", "segment", "cutmap", "shards")
VOLATILE = {"created_at", "wall_seconds", "manifest_sha256"}  # what differs between two builds of one artifact


def _digest(art: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file of an artifact (the manifest without its timestamps)."""
    out = {}
    for p in sorted(art.rglob("*")):
        if not p.is_file():
            continue
        if p.name == "manifest.json":
            m = {k: v for k, v in json.loads(p.read_text()).items() if k not in VOLATILE}
            out["manifest.json"] = hashlib.sha256(json.dumps(m, sort_keys=True).encode()).hexdigest()
        else:
            out[p.relative_to(art).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _clean(demo_pipeline) -> dict[str, dict[str, str]]:
    return {f"{s}/{r.key}": _digest(r.artifact.path) for s, r in demo_pipeline["results"].items()}


def _state(cache: Path) -> dict[str, dict[str, str]]:
    """Every artifact folder under the cache (an orphan without a manifest shows up too)."""
    return {f"{p.parent.name}/{p.name}": _digest(p) for p in sorted((cache / "artifacts").glob("*/*"))}


def assert_like_a_clean_run(cache: Path, demo_pipeline, stages=STAGES) -> None:
    clean = {k: v for k, v in _clean(demo_pipeline).items() if k.split("/")[0] in stages}
    assert _state(cache) == clean
    refs = {p.stem: json.loads(p.read_text())["key"] for p in (cache / "refs" / "test-skirt").glob("*.json")}
    assert refs == {s: demo_pipeline["results"][s].key for s in stages}
    assert list((cache / "tmp").iterdir()) == []
    assert not [p for p in cache.rglob("*.tmp")], "a temp file of the atomic writer survived"


def _env(cache: Path, manifests: Path) -> dict[str, str]:
    return dict(os.environ, FREECLOTH_CACHE=str(cache), FREECLOTH_MANIFESTS=str(manifests), PYTHONPATH=str(ROOT))


def _cli(cache: Path, manifests: Path, *args: str, pre: list[str] | None = None) -> subprocess.Popen:
    cmd = [*(pre or [sys.executable, str(ROOT / "cli.py")]), "-q", "preprocess", "subject", "test-skirt", *args]
    return subprocess.Popen(
        cmd, env=_env(cache, manifests), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip


@pytest.fixture
def fresh(tmp_path: Path) -> tuple[Path, Path]:
    manifests = tmp_path / "m"
    manifests.mkdir()
    write_small_manifest(manifests)
    return make_cache(tmp_path / "c").root, manifests


def test_kill_9_inside_every_stage_then_rerun(fresh, demo_pipeline) -> None:
    """One run killed inside each stage in turn (its temp folder exists, its artifact not yet), then a full run:
    every stage ran whole exactly once more, and the cache equals a clean run's."""
    cache, manifests = fresh
    for stage in STAGES:
        p = _cli(cache, manifests)
        deadline = time.time() + 120
        while time.time() < deadline and not list((cache / "tmp").glob(f"{stage}-@*-{p.pid}-*")):
            if p.poll() is not None:
                pytest.fail(f"the run ended before {stage} started: {p.communicate()[1][-500:]}")
            time.sleep(0.005)
        os.killpg(p.pid, signal.SIGKILL)  # the CLI and its worker processes
        p.communicate()
        done = [s for s in STAGES if (cache / "artifacts" / s).is_dir() and any((cache / "artifacts" / s).iterdir())]
        assert done == list(STAGES[: STAGES.index(stage)]), f"killed inside {stage}, finished: {done}"
        assert list((cache / "tmp").glob(f"{stage}-*")), "the killed stage's temp folder is what is left"
    p = _cli(cache, manifests)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert_like_a_clean_run(cache, demo_pipeline)


def test_two_concurrent_preprocess_runs(fresh, demo_pipeline) -> None:
    cache, manifests = fresh
    a, b = _cli(cache, manifests), _cli(cache, manifests)
    (oa, ea), (ob, eb) = a.communicate(timeout=300), b.communicate(timeout=300)
    assert a.returncode == 0 and b.returncode == 0, ea + eb
    status = {}
    for line in (oa + ob).splitlines():
        parts = line.split()
        if parts and parts[0] in STAGES:
            status.setdefault(parts[0], []).append(parts[1])
    assert {s: sorted(v) for s, v in status.items()} == {s: ["cached", "ran"] for s in STAGES}  # each built once
    assert_like_a_clean_run(cache, demo_pipeline)


# ------------------------------------------------------------------------------------------------------ full disk
WRAPPER = textwrap.dedent(
    """
    import errno, os, sys
    import pipeline.io as io_mod

    left = [int(os.environ["FREECLOTH_TEST_DISK_BYTES"])]

    class Full:  # a file on a disk that fills up: writes what fits, then ENOSPC
        def __init__(self, f):
            self.f = f
        def write(self, b):
            n = min(len(b), left[0])
            self.f.write(b[:n])
            left[0] -= n
            if n < len(b):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return n
        def __getattr__(self, k):
            return getattr(self.f, k)
        def __enter__(self):
            return self
        def __exit__(self, *exc):
            self.f.close()

    class Os:  # os for pipeline.io only
        def __getattr__(self, k):
            return getattr(os, k)
        def fdopen(self, *a, **k):
            return Full(os.fdopen(*a, **k))

    io_mod.os = Os()
    sys.argv = ["freecloth", *sys.argv[1:]]
    import cli
    cli.main()
    """
)


def _prepopulate(cache: Path, demo_pipeline, stages) -> None:
    for s in stages:
        r = demo_pipeline["results"][s]
        shutil.copytree(r.artifact.path, cache / "artifacts" / s / r.key)


def _assert_disk_full_error(p: tuple[int, str], cache: Path, failed: str) -> None:
    rc, err = p
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("error: ") and lines[0].endswith(": No space left on device"), lines[0]
    assert str(cache) in lines[0]  # names the file
    assert not (cache / "artifacts" / failed).exists() or not any((cache / "artifacts" / failed).iterdir())
    assert list((cache / "tmp").iterdir()) == [], "nothing half-written stays"


def test_full_disk_write_wrapper(fresh, demo_pipeline, tmp_path: Path) -> None:
    """ENOSPC part-way through views.npz of the render stage: one line, nothing half-written, the next run
    completes and matches a clean run."""
    cache, manifests = fresh
    _prepopulate(cache, demo_pipeline, ["body", "frames"])
    launcher = tmp_path / "full_disk.py"
    launcher.write_text(WRAPPER)
    env = dict(_env(cache, manifests), FREECLOTH_TEST_DISK_BYTES=str(1_000_000))  # views.npz: 2.2 MB
    cmd = [sys.executable, str(launcher), "-q", "preprocess", "subject", "test-skirt", "--until", "render"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
    _assert_disk_full_error((r.returncode, r.stderr), cache, "render")
    assert "/tmp/render-" in r.stderr and "views.npz" in r.stderr
    p = _cli(cache, manifests, "--until", "render")
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert_like_a_clean_run(cache, demo_pipeline, ("body", "frames", "render"))


def _can_mount_tmpfs(where: Path) -> bool:
    if shutil.which("unshare") is None:
        return False
    where.mkdir(parents=True, exist_ok=True)
    cmd = ["unshare", "-Urm", "sh", "-c", f"mount -t tmpfs -o size=64k tmpfs {where} && touch {where}/x"]
    return subprocess.run(cmd, capture_output=True).returncode == 0


def test_full_disk_tmpfs(fresh, demo_pipeline, tmp_path: Path) -> None:
    """A real full disk: the cache on a tmpfs (private mount namespace) with room for everything but the shards, so
    pyarrow's writer runs out of space; then the same tmpfs grown, and the run completes."""
    cache, manifests = fresh
    if not _can_mount_tmpfs(tmp_path / "probe"):
        pytest.skip("no user + mount namespace here (unshare -Urm): the write-wrapper test covers ENOSPC")
    seed = tmp_path / "seed"
    shutil.copytree(cache, seed, symlinks=True)
    _prepopulate(seed, demo_pipeline, STAGES[:-1])
    used = sum(-(-p.stat().st_size // 4096) * 4096 for p in seed.rglob("*") if p.is_file() and not p.is_symlink())
    shards = sum(f["size"] for f in demo_pipeline["results"]["shards"].artifact.manifest["files"].values())
    room_kb = (used + shards // 8) // 1024 + 64  # an eighth of the shards fits
    out = tmp_path / "out"
    out.mkdir()
    cli = f"{sys.executable} {ROOT / 'cli.py'} -q preprocess subject test-skirt"
    script = f"""
        set -u
        mount -t tmpfs -o size={room_kb}k tmpfs {cache}
        cp -a {seed}/. {cache}/
        {cli} > {out}/1.out 2> {out}/1.err; echo $? > {out}/1.rc
        ls -A {cache}/tmp > {out}/1.tmp; ls -A {cache}/artifacts > {out}/1.stages
        mount -o remount,size=256m {cache}
        {cli} > {out}/2.out 2> {out}/2.err; echo $? > {out}/2.rc
        mkdir {out}/cache && cp -a {cache}/artifacts {cache}/refs {cache}/tmp {out}/cache/
    """
    r = subprocess.run(["unshare", "-Urm", "sh", "-c", textwrap.dedent(script)], env=_env(cache, manifests))
    assert r.returncode == 0
    err1 = (out / "1.err").read_text()
    lines = err1.strip().splitlines()
    assert (out / "1.rc").read_text().strip() == "1" and len(lines) == 1 and "Traceback" not in err1, err1
    assert lines[0].endswith("No space left on device") and "shards" in lines[0] and str(cache) in lines[0]
    assert (out / "1.tmp").read_text() == "" and "shards" not in (out / "1.stages").read_text().split()
    assert (out / "2.rc").read_text().strip() == "0", (out / "2.err").read_text()
    assert_like_a_clean_run(out / "cache", demo_pipeline)


# ------------------------------------------------------------------------------------------ deterministic writes
def test_anny_model_data_is_written_deterministically(tmp_path: Path) -> None:
    """anny's own safetensors writer orders the header's metadata map at random (per process); ours writes the same
    bytes every time, atomically, as an ordinary (0644-style) file that loads back equal."""
    import dataclasses

    import torch
    from anny.models.model_data import ModelData

    from pipeline.body.anny import default_cache_dir, model_data_path, save_model_data

    data = ModelData.load_safetensors(model_data_path(default_cache_dir()))
    paths = [tmp_path / f"m{i}.safetensors" for i in range(3)]
    for p in paths:
        save_model_data(data, p)
    assert len({p.read_bytes() for p in paths}) == 1
    assert paths[0].stat().st_mode & 0o044 == 0o044 and sorted(q.name for q in tmp_path.iterdir()) == [
        p.name for p in paths
    ]
    back = ModelData.load_safetensors(paths[0])
    for f in dataclasses.fields(data):
        a, b = getattr(data, f.name), getattr(back, f.name)
        assert torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b, f.name


def test_atomic_write_on_a_full_disk_names_the_file_and_leaves_nothing(tmp_path: Path, monkeypatch) -> None:
    import errno

    import pipeline.io as io_mod

    class Full:
        def __init__(self, f) -> None:
            self.f = f

        def write(self, b: bytes) -> int:
            self.f.write(b[: len(b) // 2])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def __enter__(self) -> Full:
            return self

        def __exit__(self, *exc: object) -> None:
            self.f.close()

    real = os.fdopen

    class Os:
        def __getattr__(self, k: str):
            return getattr(os, k)

        def fdopen(self, *a, **k):
            return Full(real(*a, **k))

    monkeypatch.setattr(io_mod, "os", Os())
    target = tmp_path / "a.npz"
    with pytest.raises(OSError) as e:
        io_mod.save_npz(target, x=__import__("numpy").zeros(1000))
    assert e.value.errno == errno.ENOSPC and e.value.filename == str(target)
    assert list(tmp_path.iterdir()) == []
    from cli import environment_error

    assert environment_error(e.value) == f"{target}: No space left on device"
