"""Issue 26: ``freecloth subjects --check`` reads every frame as preprocessing does and reports every problem at
once; ``freecloth subjects`` counts ReSynth frames; invalidation follows the content of the files read."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import test_resynth_layouts
from test_resynth import SUBJECT
from test_resynth_layouts import _manifest, _write_obj, write_freecloth_layout

from pipeline.errors import FreeclothError
from pipeline.sources.resynth.check import check_resynth
from pipeline.sources.resynth.frames import load_resynth_frame
from pipeline.subject import load_subject

ROOT = Path(__file__).resolve().parents[1]
fakes = test_resynth_layouts.fakes  # the layouts' module fixture, shared


def _cli(*args: str, cache: Path, manifests: Path | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "FREECLOTH_CACHE": str(cache), "PYTHONPATH": str(ROOT)}
    if manifests is not None:
        env["FREECLOTH_MANIFESTS"] = str(manifests)
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True, env=env)


def _copy_frame(src: Path, dst: Path, **change: Any) -> Path:
    z = dict(np.load(src))
    z.update(change)
    np.savez(dst, **z)  # object arrays are pickled into the npz, as a careless writer would do
    return dst


def _bad_crc(src: Path, dst: Path) -> Path:
    """A copy of `src` with one byte of scan_pc's data flipped: the zip's CRC no longer matches."""
    shutil.copyfile(src, dst)
    with zipfile.ZipFile(dst) as z:
        info = z.getinfo("scan_pc.npy")
    with open(dst, "r+b") as fh:
        fh.seek(info.header_offset + 30 + len(info.filename) + len(info.extra) + 200)  # past the npy header
        b = fh.read(1)
        fh.seek(-1, 1)
        fh.write(bytes([b[0] ^ 0xFF]))
    return dst


def _broken_subject(fk: dict[str, Any], base: Path) -> tuple[Path, Path, dict[str, Path]]:
    root, assets = write_freecloth_layout(fk, base)
    train, test = root / SUBJECT / "train", root / SUBJECT / "test"
    good = sorted(train.glob("*.npz"))[0]
    pc = np.load(good)["scan_pc"]
    nan = pc.copy()
    nan[7, 1] = np.nan
    vt = np.load(good)["vtransf"]
    obj = np.empty(len(vt), dtype=object)
    obj[:] = list(vt)
    bad = {
        "string": _copy_frame(good, train / f"{SUBJECT}.96_seq_train.000010.npz", scan_pc=pc.astype(str)),
        "nan": _copy_frame(good, train / f"{SUBJECT}.96_seq_train.000011.npz", scan_pc=nan),
        "crc": _bad_crc(good, train / f"{SUBJECT}.96_seq_train.000012.npz"),
        "object": _copy_frame(good, test / f"{SUBJECT}.96_seq_test.000010.npz", vtransf=obj),
    }
    # a canonical body one vertex short: the check must still report everything else
    _write_obj(
        root / "minimal_body_shape" / f"{SUBJECT}.obj",
        fk["cano"][:-1],
        fk["f"][fk["f"].max(axis=1) < len(fk["cano"]) - 1],
    )
    return root, assets, bad


def test_check_reads_every_frame_and_reports_every_problem(fakes: dict[str, Any], tmp_path: Path) -> None:
    root, assets, bad = _broken_subject(fakes, tmp_path)
    n_v = len(fakes["v"])
    for p in bad.values():  # independent: each of these is a frame the frames stage's reader rejects
        with pytest.raises(FreeclothError):
            load_resynth_frame(p, n_vertices=n_v)
    manifest = _manifest(tmp_path, "rs-broken", root, assets, fakes["model_dir"])
    out = _cli("subjects", "--check", str(manifest), "--json", cache=tmp_path / "c")
    assert out.returncode == 1, out.stdout + out.stderr
    rep = json.loads(out.stdout)
    errors = [f["text"] for f in rep["findings"] if f["status"] == "error" and " files in " not in f["text"]]
    fields = {"string": "scan_pc", "nan": "scan_pc", "crc": "scan_pc", "object": "vtransf"}
    for kind, p in bad.items():  # every bad frame is named, with its field, on a line of its own
        line = [e for e in errors if str(p) in e]
        assert len(line) == 1 and fields[kind] in line[0], (kind, errors)
    assert any("contains NaN" in e for e in errors) and any(f"{SUBJECT}.obj" in e for e in errors)
    assert len(errors) == len(bad) + 1  # nothing else is wrong, and no good frame is flagged
    # item 2: the other findings survive the bad OBJ
    ok = {f["item"] for f in rep["findings"] if f["status"] == "ok"}
    assert {"data folder", "SMPL-X model", "UV assets", "cut map"} <= ok
    assert {"cut map source", "normals", "part rule", "cut-map frame"} <= set(rep["choices"])
    counts = {
        f["item"]: f["text"] for f in rep["findings"] if f["item"].startswith("frames/") and "files in" in f["text"]
    }
    assert counts["frames/train"].startswith("5 files in") and "(2 readable)" in counts["frames/train"]
    assert counts["frames/test"].startswith("2 files in") and "(1 readable)" in counts["frames/test"]
    # the table lists the same problems (rich folds long paths: compare without whitespace)
    out = _cli("subjects", "--check", str(manifest), cache=tmp_path / "c")
    flat = "".join(out.stdout.replace("│", "").split())
    assert out.returncode == 1 and all("".join(str(p).split()) in flat for p in bad.values())
    assert f"{len(errors) + 2}problem(s)" in flat  # and the two splits' summary rows


def test_check_progress_sees_every_frame(fakes: dict[str, Any], tmp_path: Path) -> None:
    root, assets, _ = _broken_subject(fakes, tmp_path)
    seen: list[Any] = []

    class Rec:
        def total(self, n: int) -> None:
            seen.append(("total", n))

        def advance(self) -> None:
            seen.append("frame")

    s = load_subject(_manifest(tmp_path, "rs-p", root, assets, fakes["model_dir"]))
    rep = check_resynth(s, Rec())
    n_files = len(list((root / SUBJECT).glob("t*/*.npz")))
    assert seen[0] == ("total", n_files) and seen.count("frame") == n_files and not rep.ok


def test_subjects_lists_resynth_frame_counts(fakes: dict[str, Any], tmp_path: Path) -> None:
    root, assets = write_freecloth_layout(fakes, tmp_path / "data")
    mdir = tmp_path / "manifests"
    mdir.mkdir()
    _manifest(mdir, "rs-count", root, assets, fakes["model_dir"])
    (tmp_path / "nowhere").mkdir()  # a data folder without the subject (not mounted yet, say)
    _manifest(mdir, "rs-gone", tmp_path / "nowhere", assets, fakes["model_dir"])
    out = _cli("subjects", "--json", cache=tmp_path / "c", manifests=mdir)
    assert out.returncode == 0, out.stderr
    rows = {r["id"]: r for r in json.loads(out.stdout)}
    n = {sp: len(list((root / SUBJECT / sp).glob(f"{SUBJECT}*.npz"))) for sp in ("train", "test")}
    assert n["train"] > 0 and n["test"] > 0
    assert rows["rs-count"]["train"] == n["train"] and rows["rs-count"]["test"] == n["test"]
    assert rows["rs-count"]["frames"] == n["train"] + n["test"]
    assert rows["rs-gone"]["frames"] is None and "nowhere" in rows["rs-gone"]["problem"]
    out = _cli("subjects", cache=tmp_path / "c", manifests=mdir)
    line = next(ln for ln in out.stdout.splitlines() if "rs-count" in ln)
    assert line.split("│")[4].strip() == str(n["train"] + n["test"]) and "nowhere" in out.stdout
