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


# --------------------------------------------------------------------------------------------------------------------
# Items 9 and 10: keys follow the content of the files read


def _keys(subject: Any) -> dict[str, str]:
    from pipeline.dag import PIPELINE

    return {p.stage.name: p.key for p in PIPELINE.plan(subject, ["shards"])}


def test_keys_follow_the_content_of_what_is_read(fakes: dict[str, Any], tmp_path: Path) -> None:
    import pickle

    import pyarrow.parquet as pq

    from pipeline.dag import PIPELINE
    from pipeline.engine.cache import Cache
    from pipeline.engine.filehash import use_hash_memo
    from pipeline.io import load_npz

    root, assets = write_freecloth_layout(fakes, tmp_path)
    md = fakes["model_dir"]
    subject = load_subject(_manifest(tmp_path, "rs-keys", root, assets, md))
    use_hash_memo(tmp_path / "cache")
    cache = Cache(tmp_path / "cache")
    base = _keys(subject)
    files = PIPELINE.plan(subject, ["body"])[0].params.files_sha256
    assert sorted(files) == ["minimal_body_shape", "model/SMPLX_NEUTRAL.npz", "uv_assets/uv_bary", "uv_assets/uv_mask"]
    # item 9: another model file beside the one read changes nothing
    np.savez(md / "SMPLH_FEMALE.npz", v_template=np.zeros((3, 3)))
    np.savez(md / "smplx" / "SMPLX_MALE.npz", v_template=np.zeros((3, 3)))
    assert _keys(subject) == base
    # item 10: files that are not read (val/, other names) and a bare mtime change leave every key
    frame = sorted((root / SUBJECT / "train").glob("*.npz"))[0]
    (root / SUBJECT / "val").mkdir()
    shutil.copyfile(frame, root / SUBJECT / "val" / frame.name)
    shutil.copyfile(frame, root / SUBJECT / "train" / "other_subject.000001.npz")
    res = PIPELINE.run(subject, cache, ["shards"])
    os.utime(frame, ns=(1, 1))
    assert _keys(subject) == base
    assert all(r.status == "cached" for r in PIPELINE.run(subject, cache, ["shards"]).values())
    memo = json.loads((tmp_path / "cache" / "file-hashes.json").read_text())
    assert memo[str(frame.resolve())][3] == 1  # the memo follows the new mtime, the key did not
    # editing cut_map.pkl stales the cut map and what follows only
    labels = fakes["labels"].copy()
    labels[:25] = 2 - labels[:25]
    assert np.any(labels != fakes["labels"])
    with open(root / "cut_map.pkl", "wb") as fh:
        pickle.dump({SUBJECT: labels}, fh)
    new = _keys(subject)
    changed = {k for k in base if new[k] != base[k]}
    assert changed == {"cutmap", "shards"}
    res = PIPELINE.run(subject, cache, ["shards"])
    assert [n for n, r in res.items() if r.status == "ran"] == ["cutmap", "shards"]
    np.testing.assert_array_equal(load_npz(res["cutmap"].artifact.file("cutmap.npz"))["labels"], labels)
    # the shards' gt_label column is the edited official map, in every frame (independent: read the Parquet back)
    n = len(labels)
    for p in sorted(res["shards"].artifact.path.glob("*/body-*.parquet")):
        t = pq.read_table(p, columns=["frame", "gt_label"])
        gt = np.asarray(t.column("gt_label").to_numpy(), dtype=np.int64).reshape(-1, n)
        assert np.all(gt == labels[None])
    # a frame's content is read: changing it stales the frames and everything after them, not the body
    z = dict(np.load(frame))
    z["scan_pc"] = z["scan_pc"] + 1e-3
    np.savez(frame, **z)
    after = _keys(subject)
    assert after["body"] == new["body"] and all(after[k] != new[k] for k in ("frames", "render", "cutmap", "shards"))


# --------------------------------------------------------------------------------------------------------------------
# Items 4-6: what `cutmap` and `inspect` print and what the cutmap artifact records


def test_cutmap_and_inspect_print_the_choices(fakes: dict[str, Any], tmp_path: Path) -> None:
    root, assets = write_freecloth_layout(fakes, tmp_path / "with")
    bare, bare_assets = write_freecloth_layout(fakes, tmp_path / "without", cut_map=False)
    cache = tmp_path / "cache"
    off = _manifest(tmp_path, "rs-off", root, assets, fakes["model_dir"])
    ours = _manifest(tmp_path, "rs-ours", bare, bare_assets, fakes["model_dir"])
    wide = {"COLUMNS": "400"}
    os.environ.update(wide)
    try:
        out = _cli("cutmap", str(off), cache=cache)
        assert out.returncode == 0, out.stderr
        assert f"(official: FreeCloth's {root / 'cut_map.pkl'}; default: {root / 'cut_map.pkl'} is there)" in out.stdout
        frame = f"{SUBJECT}/train/{SUBJECT}.96_seq_train.000002.npz"
        assert f"cut-map frame: 1 ({frame})" in out.stdout and "ours vs the official map: IoU generated" in out.stdout
        out = _cli("cutmap", str(ours), cache=cache)
        assert out.returncode == 0, out.stderr
        searched = f"searched: {bare / 'cut_map.pkl'}"
        assert "(ours, geometric segmenter; default: no cut_map.pkl found (" + searched in out.stdout
        # rich markup must not eat the bracketed manifest keys of the notes
        body = _cli("inspect", "rs-off/body", cache=cache).stdout
        assert "[resynth.canonical: subject]" in body and "[resynth.part_rule]" in body
        cut = _cli("inspect", "rs-ours/cutmap", cache=cache).stdout
        assert "note: cut map: ours, computed by freecloth from the geometric segment masks" in cut
        assert f"({searched})) [stages.cutmap.source]" in cut
    finally:
        for k in wide:
            os.environ.pop(k)


# --------------------------------------------------------------------------------------------------------------------
# Item 7: the shards' body normal column follows body.normals


def test_shard_body_normals_follow_the_normals_choice(fakes: dict[str, Any], tmp_path: Path) -> None:
    from model.train.data import ShardReader
    from pipeline.dag import PIPELINE
    from pipeline.engine.cache import Cache
    from pipeline.stages.body import load_body
    from pipeline.stages.frames import load_frame

    root, assets = write_freecloth_layout(fakes, tmp_path)
    cache = Cache(tmp_path / "cache")
    cols = {"body": ("normal",)}
    got = {}
    for kind in ("face", "vertex"):
        extra = {"body__normals": kind} if kind == "vertex" else {}  # face: ReSynth's default, unset
        res = PIPELINE.run(load_subject(_manifest(tmp_path, f"rs-{kind}", root, assets, fakes["model_dir"], **extra)),
                           cache, ["shards"])  # fmt: skip
        reader = ShardReader(res["shards"].artifact.path, "train", cols)
        frame = load_frame(res["frames"].artifact, 0)
        body = load_body(res["body"].artifact)
        got[kind] = reader.read(0)["body_normal"]
        if kind == "face":  # independent: FreeCloth's (v1 - v0) x (v2 - v1) on the posed body, at each point's face
            t = frame["posed_vertices"].astype(np.float64)[body["faces"][body["bp_face"]]]
            n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 1])
            np.testing.assert_allclose(got[kind], n / np.linalg.norm(n, axis=1, keepdims=True), atol=1e-5)
    ang = np.degrees(np.arccos(np.clip((got["face"] * got["vertex"]).sum(1), -1.0, 1.0)))
    assert ang.max() > 5.0  # the vertex-normal column is another column


# --------------------------------------------------------------------------------------------------------------------
# Item 8: FreeCloth's smplx_face_part.json gives the unclothed and leg parts


def _face_lists(v: np.ndarray, f: np.ndarray) -> dict[str, list[int]]:
    """Region face lists of the fake ellipsoid body (SMPL-X axes), in FreeCloth's json layout; feet and leftleg share
    some faces, as FreeCloth's do."""
    c = v[f].mean(axis=1)
    x, y = c[:, 0], c[:, 1]
    pick = lambda m: [int(i) for i in np.flatnonzero(m)]  # noqa: E731
    return {
        "head": pick(y > 0.6),
        "hand": pick((np.abs(x) > 0.18) & (np.abs(y) < 0.2)),
        "feet": pick(y < -0.75),
        "leftupleg": pick((y < -0.2) & (y >= -0.5) & (x > 0)),
        "rightupleg": pick((y < -0.2) & (y >= -0.5) & (x <= 0)),
        "leftleg": pick((y < -0.5) & (x > 0)),
        "rightleg": pick((y < -0.5) & (y >= -0.75) & (x <= 0)),
        "body": pick(np.abs(y) <= 0.6),
    }


def test_face_part_lists_give_the_unclothed_and_leg_parts(fakes: dict[str, Any], tmp_path: Path) -> None:
    from pipeline.body.parts import LEG_PARTS, UNCLOTHED_PARTS, Part
    from pipeline.dag import PIPELINE
    from pipeline.sources.resynth.assets import resynth_body

    root, assets = write_freecloth_layout(fakes, tmp_path)
    v, f = fakes["v"], fakes["f"]
    lists = _face_lists(v, f)
    assert set(lists["feet"]) & set(lists["leftleg"])
    (assets / "smplx_face_part.json").write_text(json.dumps(lists))
    official = load_subject(_manifest(tmp_path, "rs-fp", root, assets, fakes["model_dir"]))
    skinning = load_subject(
        _manifest(tmp_path, "rs-sk", root, assets, fakes["model_dir"], resynth__face_parts="skinning")
    )
    arrays, choices = resynth_body(official.resynth, official.body)
    plain, _ = resynth_body(skinning.resynth, skinning.body)
    # independent: each body point's part from the lists themselves (unclothed lists first, side by centroid x)
    left = v[f].mean(axis=1)[:, 0] > 0
    want = np.full(len(f), 255)
    order = [("rightleg", Part.LOWERLEG_R), ("leftleg", Part.LOWERLEG_L), ("rightupleg", Part.UPPERLEG_R),
             ("leftupleg", Part.UPPERLEG_L)]  # fmt: skip
    for key, part in order:
        want[lists[key]] = part
    for key, (pl, pr) in (("feet", (Part.FOOT_L, Part.FOOT_R)), ("hand", (Part.HAND_L, Part.HAND_R))):
        ids = np.asarray(lists[key])
        want[ids] = np.where(left[ids], pl, pr)
    want[lists["head"]] = Part.HEAD
    on = want[arrays["bp_face"]]
    listed = on != 255
    np.testing.assert_array_equal(arrays["bp_part"][listed], on[listed])
    special = [int(p) for p in (*UNCLOTHED_PARTS, *LEG_PARTS)]
    assert not np.isin(arrays["bp_part"][~listed], special).any()  # off the lists: never unclothed or a leg
    n_u = int(np.isin(arrays["bp_face"], lists["head"] + lists["hand"] + lists["feet"]).sum())
    assert choices["face_parts_counts"]["unclothed"] == n_u
    assert choices["face_parts_file"] == str(assets / "smplx_face_part.json")
    diff = int(np.sum(arrays["bp_part"] != plain["bp_part"]))
    assert diff > 0 and choices["body_points_differing_from_skinning"] == diff
    assert choices["skinning_counts"]["unclothed"] == int(np.isin(plain["bp_part"], special[:5]).sum())
    # the file is read, so it is in the body key; 'skinning' reads and keys nothing of it
    files = PIPELINE.plan(official, ["body"])[0].params.files_sha256
    assert "uv_assets/face_parts" in files
    assert "uv_assets/face_parts" not in PIPELINE.plan(skinning, ["body"])[0].params.files_sha256
    key = PIPELINE.plan(official, ["body"])[0].key
    lists["head"] = lists["head"][:-1]
    (assets / "smplx_face_part.json").write_text(json.dumps(lists))
    assert PIPELINE.plan(official, ["body"])[0].key != key
