"""ReSynth as a FreeCloth user has it (issue 17): files written in POP's and FreeCloth's published folder layouts, and
every departure from the official reader either gone or a named choice that is recorded (cut map source, canonical
body, UV layouts, train-only canonical frame, face normals, SkiRT's part rule, ``subjects --check``)."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation
from test_resynth import RES, SUBJECT, _atlas_uvs, _fake_body, _frame_file, _write_model

from pipeline.body.arrays import BODY_KEYS
from pipeline.body.parts import Part, point_parts
from pipeline.body.points import rasterize_uv
from pipeline.body.smplx import SMPLX_PARENTS, SMPLX_TO_FREECLOTH, load_smplx_model, smplx_vertex_parts
from pipeline.errors import FreeclothError, ManifestError
from pipeline.sources.resynth.assets import resynth_body, resynth_body_arrays
from pipeline.sources.resynth.frames import frame_canonical_distance, list_resynth_frames, resynth_index
from pipeline.sources.resynth.layout import resolve_layout, uv_file_names
from pipeline.subject import load_subject

ROOT = Path(__file__).resolve().parents[1]
MASK, BARY = uv_file_names(RES)
A = SMPLX_TO_FREECLOTH


# --------------------------------------------------------------------------------------------------------------------
# Writers of the two published layouts


@pytest.fixture(scope="module")
def fakes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("layouts")
    v, f, j = _fake_body()
    uvs = _atlas_uvs(len(f), tiny_every=9)
    model_dir = tmp / "smplx_models"
    _write_model(model_dir / "smplx", v, f, j, uvs)
    bp = rasterize_uv(uvs, RES)
    mask = np.full((RES, RES), -1, dtype=np.int32)
    mask[bp.pixel[:, 0], bp.pixel[:, 1]] = bp.face
    bary = np.zeros((RES * RES, 3), dtype=np.float32)
    bary[bp.pixel[:, 0] * RES + bp.pixel[:, 1]] = bp.bary
    cano = np.round(v * 1.02 + np.array([0.0, 0.01, 0.0]), 6)
    labels = np.zeros(len(bp), dtype=np.int64)
    labels[bp.pixel[:, 0] > RES // 3] = 1
    labels[bp.pixel[:, 0] > 2 * RES // 3] = 2
    return {"tmp": tmp, "v": v, "f": f, "j": j, "bp": bp, "mask": mask, "bary": bary, "cano": cano,
            "model_dir": model_dir, "labels": labels}  # fmt: skip


def _write_obj(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fh.writelines(f"v {a:.6f} {b:.6f} {c:.6f}\n" for a, b, c in v)
        fh.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)


def _write_frames(subject_dir: Path, cano: np.ndarray, splits: tuple[str, ...] = ("train", "test")) -> None:
    """train: a big and a small rotation; test: the identity (nearest canonical overall); val: one more."""
    n = len(cano)
    rng = np.random.default_rng(0)
    big = Rotation.random(n, random_state=1).as_matrix()
    small = Rotation.from_rotvec(0.2 * rng.normal(size=(n, 3))).as_matrix()
    eye = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    plan = {
        "train": [(big, 1), (small, 2)],
        "test": [(eye, 3)],
        "val": [(small, 4)],
    }
    for split in splits:
        d = subject_dir / split
        d.mkdir(parents=True, exist_ok=True)
        for k, (rot, seed) in enumerate(plan[split]):
            _frame_file(d / f"{SUBJECT}.96_seq_{split}.{k + 1:06d}.npz", cano, rot, np.zeros(3), seed, four=k == 0)


def write_freecloth_layout(fk: dict[str, Any], base: Path, cut_map: bool = True) -> tuple[Path, Path]:
    """FreeCloth's README: data/resynth/{minimal_body_shape/, <subject>/{train,test}, cut_map.pkl, faces_mask.pkl};
    assets/ flat with the two rasters and no faces file. Returns (root, assets)."""
    root, assets = base / "data" / "resynth", base / "assets"
    _write_obj(root / "minimal_body_shape" / f"{SUBJECT}.obj", fk["cano"], fk["f"])
    _write_frames(root / SUBJECT, fk["cano"])
    if cut_map:
        with open(root / "cut_map.pkl", "wb") as fh:
            pickle.dump({SUBJECT: fk["labels"]}, fh)
        with open(root / "faces_mask.pkl", "wb") as fh:
            pickle.dump({SUBJECT: np.zeros(len(fk["f"]), np.int64)}, fh)
    assets.mkdir(parents=True)
    np.save(assets / MASK, fk["mask"])
    np.save(assets / BARY, fk["bary"])
    return root, assets


def write_pop_layout(fk: dict[str, Any], base: Path, minimal_body: bool = False) -> tuple[Path, Path]:
    """POP's README: data/resynth/packed/<subject>/{train,test,val}; assets/uv_masks/, assets/bary_coords_uv_map/,
    assets/smplx_faces.npy. Returns (root = data/resynth, assets)."""
    root, assets = base / "data" / "resynth", base / "assets"
    _write_frames(root / "packed" / SUBJECT, fk["cano"], ("train", "test", "val"))
    if minimal_body:  # a FreeCloth helper unpacked into data/resynth, beside packed/
        _write_obj(root / "minimal_body_shape" / f"{SUBJECT}.obj", fk["cano"], fk["f"])
    (assets / "uv_masks").mkdir(parents=True)
    (assets / "bary_coords_uv_map").mkdir()
    np.save(assets / "uv_masks" / MASK, fk["mask"])
    np.save(assets / "bary_coords_uv_map" / BARY, fk["bary"])
    np.save(assets / "smplx_faces.npy", fk["f"].astype(np.uint32))
    return root, assets


def _manifest(tmp: Path, name: str, root: Path, assets: Path, model_dir: Path, **extra: Any) -> Path:
    m: dict[str, Any] = {
        "id": name,
        "source": "resynth",
        "body": {"model": "smplx", "model_path": str(model_dir), "uv_resolution": RES},
        "frames": {"scan_points": 1000},
        "resynth": {"root": str(root), "subject": SUBJECT, "uv_assets": str(assets)},
        "stages": {"render": {"resolution": 128}, "shards": {"frames_per_shard": 2, "leg_samples": 16}},
    }
    for k, v in extra.items():
        section, _, key = k.partition("__")
        if section == "cutmap":
            m["stages"]["cutmap"] = {key: v}
        else:
            m[section][key] = v
    p = tmp / f"{name}.yaml"
    p.write_text(yaml.safe_dump(m))
    return p


def _one_line(e: pytest.ExceptionInfo[FreeclothError]) -> str:
    assert "\n" not in str(e.value)
    return str(e.value)


# --------------------------------------------------------------------------------------------------------------------
# Items 2 and 3: both layouts, the canonical body, the faces


def test_both_layouts_give_the_same_body(fakes: dict[str, Any], tmp_path: Path) -> None:
    fc_root, fc_assets = write_freecloth_layout(fakes, tmp_path / "fc")
    pop_root, pop_assets = write_pop_layout(fakes, tmp_path / "pop", minimal_body=True)
    md = fakes["model_dir"]
    fc = resynth_body_arrays(fc_root, SUBJECT, fc_assets, md, RES)
    pop = resynth_body_arrays(pop_root, SUBJECT, pop_assets, md, RES)
    packed = resynth_body_arrays(pop_root / "packed", SUBJECT, pop_assets, md, RES)  # root = the packed folder
    repo = resynth_body_arrays(fc_root, SUBJECT, tmp_path / "pop", md, RES)  # a repo checkout: its assets/ is found
    for k in BODY_KEYS:
        for other in (pop, packed, repo):
            np.testing.assert_array_equal(fc[k], other[k], err_msg=k)
    # the canonical body is the subject's OBJ (not v_template), in freecloth axes
    np.testing.assert_allclose(fc["canonical_vertices"], fakes["cano"] @ A.T, atol=1e-6)
    assert len(fc["bp_face"]) == len(fakes["bp"]) and np.array_equal(fc["bp_face"], fakes["bp"].face)
    lay = resolve_layout(pop_root, SUBJECT)
    assert lay.layout == "pop" and lay.subject_dir == pop_root / "packed" / SUBJECT and lay.extra_splits == ("val",)
    assert resolve_layout(fc_root, SUBJECT).layout == "freecloth"
    # the choices are recorded with where the faces came from
    s = load_subject(_manifest(tmp_path, "rs-fc", fc_root, fc_assets, md))
    _, choices = resynth_body(s.resynth, s.body)
    assert choices["uv_layout"] == "freecloth" and choices["faces_from"].endswith("SMPLX_NEUTRAL.npz")
    assert choices["canonical"] == "subject" and choices["canonical_file"].endswith(f"{SUBJECT}.obj")
    s = load_subject(_manifest(tmp_path, "rs-pop", pop_root, pop_assets, md))
    assert resynth_body(s.resynth, s.body)[1]["faces_from"].endswith("smplx_faces.npy")


def test_missing_canonical_body_is_an_error_unless_template(fakes: dict[str, Any], tmp_path: Path) -> None:
    from pipeline.dag import PIPELINE

    root, assets = write_pop_layout(fakes, tmp_path)
    with pytest.raises(FreeclothError) as e:
        resynth_body_arrays(root, SUBJECT, assets, fakes["model_dir"], RES)
    msg = _one_line(e)
    for p in (root / "minimal_body_shape", root / "packed" / "minimal_body_shape"):
        assert str(p / f"{SUBJECT}.obj") in msg
    assert "resynth.canonical: template" in msg
    # ... and before any work: planning the DAG already fails
    with pytest.raises(FreeclothError) as e:
        PIPELINE.plan(load_subject(_manifest(tmp_path, "rs-a", root, assets, fakes["model_dir"])), ["shards"])
    assert str(root / "minimal_body_shape" / f"{SUBJECT}.obj") in _one_line(e)
    # explicit template: the SMPL-X v_template, recorded as such
    tpl = resynth_body_arrays(root, SUBJECT, assets, fakes["model_dir"], RES, canonical="template")
    np.testing.assert_allclose(tpl["canonical_vertices"], fakes["v"] @ A.T, atol=1e-6)
    s = load_subject(_manifest(tmp_path, "rs-b", root, assets, fakes["model_dir"], resynth__canonical="template"))
    assert resynth_body(s.resynth, s.body)[1]["canonical_file"].endswith("(v_template)")


def test_faces_file_must_equal_the_model_faces(fakes: dict[str, Any], tmp_path: Path) -> None:
    root, assets = write_pop_layout(fakes, tmp_path, minimal_body=True)
    f = fakes["f"].copy()
    f[0] = f[0, ::-1]
    np.save(assets / "smplx_faces.npy", f)
    with pytest.raises(FreeclothError) as e:
        resynth_body_arrays(root, SUBJECT, assets, fakes["model_dir"], RES)
    msg = _one_line(e)
    assert str(assets / "smplx_faces.npy") in msg and "SMPLX_NEUTRAL.npz" in msg
    (assets / "uv_masks" / MASK).unlink()
    with pytest.raises(FreeclothError) as e:  # half an asset set: the missing file and where it was looked for
        resynth_body_arrays(root, SUBJECT, assets, fakes["model_dir"], RES)
    assert str(assets / "uv_masks" / MASK) in _one_line(e) and str(assets / MASK) in str(e.value)


# --------------------------------------------------------------------------------------------------------------------
# Item 4: the near-canonical frame comes from the train split


def test_canonical_frame_from_train_only(fakes: dict[str, Any], tmp_path: Path) -> None:
    root, _ = write_freecloth_layout(fakes, tmp_path, cut_map=False)
    refs = list_resynth_frames(root, SUBJECT)
    dist = [frame_canonical_distance(r.path) for r in refs]
    splits = [r.split for r in refs]
    assert splits == ["train", "train", "test"] and int(np.argmin(dist)) == 2  # the test frame is the closest overall
    best_train = min((d, i) for i, (d, s) in enumerate(zip(dist, splits, strict=True)) if s == "train")[1]
    assert resynth_index(root, SUBJECT)["canonical_frame"] == best_train == 1
    assert resynth_index(root, SUBJECT, splits=("test",))["canonical_frame"] == 0  # no train split: all frames


# --------------------------------------------------------------------------------------------------------------------
# Items 6 and 7: normals and part labels


def test_face_normals_option(fakes: dict[str, Any], tmp_path: Path) -> None:
    root, assets = write_freecloth_layout(fakes, tmp_path, cut_map=False)
    md = fakes["model_dir"]
    face = resynth_body_arrays(root, SUBJECT, assets, md, RES)  # ReSynth default: FreeCloth's face normals
    vert = resynth_body_arrays(root, SUBJECT, assets, md, RES, normals="vertex")
    # independent: FreeCloth's (v1 - v0) x (v2 - v1) on the canonical (axis-mapped) body, at each point's face
    t = (fakes["cano"] @ A.T)[fakes["f"][face["bp_face"]]]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 1])
    np.testing.assert_allclose(face["bp_normal"], n / np.linalg.norm(n, axis=1, keepdims=True), atol=1e-6)
    # ours: the barycentric blend of unit area-weighted vertex normals, renormalised
    vn = np.zeros_like(face["canonical_vertices"], dtype=np.float64)
    tri = face["canonical_vertices"][fakes["f"]].astype(np.float64)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    for k in range(3):
        np.add.at(vn, fakes["f"][:, k], fn)
    vn /= np.linalg.norm(vn, axis=1, keepdims=True)
    blend = np.einsum("nk,nkd->nd", face["bp_bary"], vn[fakes["f"][face["bp_face"]]])
    np.testing.assert_allclose(vert["bp_normal"], blend / np.linalg.norm(blend, axis=1, keepdims=True), atol=1e-5)
    ang = np.degrees(np.arccos(np.clip((face["bp_normal"] * vert["bp_normal"]).sum(1), -1, 1)))
    assert ang.max() > 5.0  # a real difference on a coarse body
    for k in set(BODY_KEYS) - {"bp_normal"}:
        np.testing.assert_array_equal(face[k], vert[k], err_msg=k)


def test_skirt_part_rule() -> None:
    """SkiRT merges joints > 21 into their body ancestor before the argmax; ours took the 55-way argmax."""
    w = np.zeros((5, 55))
    w[0, [18, 20, 25]] = [0.4, 0.3, 0.3]  # elbow leads, but wrist + finger = 0.6: a hand under SkiRT's rule
    w[1, [9, 15, 22]] = [0.4, 0.25, 0.35]  # spine3 leads, head + jaw = 0.6: the head
    w[2, [18, 20, 26, 27]] = [0.45, 0.05, 0.25, 0.25]  # two finger joints together outweigh the elbow
    w[3, [4, 7]] = [0.3, 0.7]  # plain ankle: the same under both
    w[4, [21, 41]] = [0.45, 0.55]  # a finger joint wins the 55-way argmax: a hand under both
    dominant = [Part.ARM_L, Part.TORSO, Part.ARM_L, Part.FOOT_L, Part.HAND_R]
    skirt = [Part.HAND_L, Part.HEAD, Part.HAND_L, Part.FOOT_L, Part.HAND_R]
    np.testing.assert_array_equal(smplx_vertex_parts(w, "dominant"), np.array(dominant, np.uint8))
    np.testing.assert_array_equal(smplx_vertex_parts(w, "skirt"), np.array(skirt, np.uint8))
    # the file's kinematic tree is the one walked: a finger hung under the elbow merges into the arm
    par = SMPLX_PARENTS.copy()
    par[25] = 18
    assert smplx_vertex_parts(w[:1], "skirt", par)[0] == Part.ARM_L
    with pytest.raises(ValueError):
        smplx_vertex_parts(w, "bogus")  # type: ignore[arg-type]


def test_part_rule_in_the_body_artifact(fakes: dict[str, Any], tmp_path: Path) -> None:
    """A model whose finger weights overtake the forearm: the rules differ, the count is recorded exactly."""
    v, f, j = fakes["v"], fakes["f"], fakes["j"]
    md = tmp_path / "models"
    path = _write_model(md, v, f, j, None)
    z = dict(np.load(path))
    w = z["weights"].copy()
    arm = np.flatnonzero(j == 16)[:12]  # some left-shoulder vertices: shoulder 0.4, wrist 0.3, a finger 0.3
    w[arm] = 0.0
    w[arm, 16], w[arm, 20], w[arm, 30] = 0.4, 0.3, 0.3
    z["weights"] = w
    np.savez(path, **z)
    root, assets = write_freecloth_layout(fakes, tmp_path, cut_map=False)
    m = load_smplx_model(md)
    assert np.all(m.vertex_parts("skirt")[arm] == Part.HAND_L) and np.all(m.vertex_parts("dominant")[arm] == Part.ARM_L)
    s = load_subject(_manifest(tmp_path, "rs-parts", root, assets, md))
    arrays, choices = resynth_body(s.resynth, s.body)
    alt = point_parts(m.vertex_parts("dominant"), f, arrays["bp_face"], arrays["bp_bary"])
    expected = int(np.sum(alt != arrays["bp_part"]))
    assert expected > 0 and choices["body_points_differing_under_dominant"] == expected
    assert choices["part_rule"] == "skirt" and choices["normals"] == "face"


# --------------------------------------------------------------------------------------------------------------------
# Item 1: the cut map source, through the DAG


def test_cutmap_source_official_by_default(fakes: dict[str, Any], tmp_path: Path) -> None:
    from pipeline.dag import PIPELINE
    from pipeline.engine.cache import Cache
    from pipeline.io import load_npz
    from pipeline.stages.cutmap import cutmap_accuracy

    root, assets = write_freecloth_layout(fakes, tmp_path)
    cache = Cache(tmp_path / "cache")
    official = load_subject(_manifest(tmp_path, "rs-off", root, assets, fakes["model_dir"]))  # cut_map.pkl found
    ours = load_subject(_manifest(tmp_path, "rs-ours", root, assets, fakes["model_dir"], cutmap__source="ours"))
    res_o = PIPELINE.run(official, cache, ["shards"])
    res_u = PIPELINE.run(ours, cache, ["cutmap"])
    assert res_u["segment"].status == "cached"  # only the choice differs
    lab_o = load_npz(res_o["cutmap"].artifact.file("cutmap.npz"))["labels"]
    lab_u = load_npz(res_u["cutmap"].artifact.file("cutmap.npz"))["labels"]
    np.testing.assert_array_equal(lab_o, fakes["labels"])  # FreeCloth's labels are the artifact's cut map
    np.testing.assert_array_equal(load_npz(res_o["shards"].artifact.file("subject.npz"))["cutmap"], fakes["labels"])
    st_o = res_o["cutmap"].artifact.manifest["stats"]
    st_u = res_u["cutmap"].artifact.manifest["stats"]
    assert st_o["source"] == "official" and st_u["source"] == "ours"
    assert res_o["cutmap"].artifact.manifest["params"]["source"] == "official"
    # the IoU of ours against the official map, in both manifests and in the printed notes
    iou = cutmap_accuracy(lab_u, fakes["labels"])
    for st in (st_o, st_u):
        for k, val in iou.items():
            assert st["accuracy"][k] == pytest.approx(val, abs=1e-4)
        assert any(f"generated {iou['iou_generated']:.3f}" in n for n in st["notes"])
    assert st_o["ours_counts"] == {str(k): int((lab_u == k).sum()) for k in range(3)}
    # the cut map file is found beside the subject folder: the cutmap stage reads it and says so
    assert st_o["cut_map_file"] == st_u["cut_map_file"] == str(root / "cut_map.pkl")
    assert st_o["source_why"] == f"default: {root / 'cut_map.pkl'} is there"
    assert st_u["source_why"] == "as written in the manifest"
    assert res_o["frames"].artifact.manifest["stats"]["canonical_frame"] == 1  # the best train frame
    name = f"{SUBJECT}/train/{SUBJECT}.96_seq_train.000002.npz"
    assert st_o["frame_file"] == res_o["frames"].artifact.manifest["stats"]["canonical_frame_file"] == name
    # item 5: evaluation of these shards picks the official pinhole camera although the loader made them Z up
    from model.eval.plan import camera_kind, up_axis_of
    from pipeline.readers import shards_source

    shards = res_o["shards"].artifact.path
    cano = load_npz(shards / "subject.npz")["canonical_vertices"]
    assert shards_source(shards) == "resynth" and up_axis_of(cano) == "z"
    assert camera_kind(up_axis_of(cano), shards_source(shards)) == "pinhole"
    assert shards_source(tmp_path) is None


def test_cutmap_source_errors(fakes: dict[str, Any], tmp_path: Path) -> None:
    from pipeline.dag import PIPELINE

    root, assets = write_freecloth_layout(fakes, tmp_path, cut_map=False)
    p = _manifest(tmp_path, "rs-x", root, assets, fakes["model_dir"], cutmap__source="official")
    with pytest.raises(FreeclothError) as e:
        PIPELINE.plan(load_subject(p), ["cutmap"])
    assert "stages.cutmap.source" in _one_line(e) and str(root / "cut_map.pkl") in str(e.value)
    p = _manifest(tmp_path, "rs-y", root, assets, fakes["model_dir"], cutmap__source="theirs")
    with pytest.raises(ManifestError) as e:
        load_subject(p)
    assert "stages.cutmap.source" in _one_line(e)
    demo = (ROOT / "manifests" / "demo-skirt.yaml").read_text() + "\n"
    d = yaml.safe_load(demo)
    d.setdefault("stages", {})["cutmap"] = {"source": "official"}
    (tmp_path / "demo-skirt.yaml").write_text(yaml.safe_dump(d))
    with pytest.raises(ManifestError) as e:
        load_subject(tmp_path / "demo-skirt.yaml")
    assert "stages.cutmap.source" in _one_line(e) and "ReSynth" in str(e.value)


# --------------------------------------------------------------------------------------------------------------------
# Item 8: freecloth subjects --check


def _cli(*args: str, cache: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "FREECLOTH_CACHE": str(cache)}
    return subprocess.run([sys.executable, str(ROOT / "cli.py"), *args], capture_output=True, text=True, env=env)


def test_subjects_check(fakes: dict[str, Any], tmp_path: Path) -> None:
    fc_root, fc_assets = write_freecloth_layout(fakes, tmp_path / "fc")
    pop_root, pop_assets = write_pop_layout(fakes, tmp_path / "pop")
    good = _manifest(tmp_path, "rs-good", fc_root, fc_assets, fakes["model_dir"])
    parts = {"head": list(range(0, 40)), "hand": list(range(40, 60)), "feet": list(range(60, 70)), "body": []}
    parts.update(
        {
            k: list(range(70 + 10 * i, 80 + 10 * i))
            for i, k in enumerate(("leftupleg", "leftleg", "rightupleg", "rightleg"))
        }
    )
    (fc_assets / "smplx_face_part.json").write_text(json.dumps(parts))  # FreeCloth ships it beside the rasters
    n_unclothed = int(np.isin(fakes["bp"].face, np.arange(70)).sum())
    out = _cli("subjects", "--check", str(good), "--json", cache=tmp_path / "c")
    assert out.returncode == 0, out.stdout + out.stderr
    rep = json.loads(out.stdout)
    text = " ".join(f["text"] for f in rep["findings"])
    assert rep["ok"] and str(fc_root / SUBJECT) in text and str(fc_root / "cut_map.pkl") in text
    assert f"{len(fakes['bp'])} body points" in text and f"{len(fakes['labels'])} labels" in text
    assert "2 files in" in text and "1 files in" in text and "faces_mask.pkl" in text
    assert f"unclothed (head/hand/feet) {n_unclothed} body points" in text
    assert rep["choices"]["face parts"].startswith(str(fc_assets / "smplx_face_part.json"))
    ch = rep["choices"]
    assert ch["cut map source"].startswith("official (default: the file is there)")
    assert ch["canonical body"].startswith(str(fc_root / "minimal_body_shape" / f"{SUBJECT}.obj"))
    assert ch["normals"].startswith("face") and "deg" in ch["normals"]
    assert ch["part rule"].startswith("skirt") and "body points get another part" in ch["part rule"]
    assert ch["cut-map frame"].startswith(f"{SUBJECT}.96_seq_train.000002.npz")
    # POP's layout without the helper files: the missing canonical body is an error, val is reported, exit 1
    (pop_root / "packed" / SUBJECT / "train" / f"{SUBJECT}.bad.000009.npz").write_bytes(b"not a zip")
    bad = _manifest(tmp_path, "rs-bad", pop_root, pop_assets, fakes["model_dir"])
    out = _cli("subjects", "--check", str(bad), cache=tmp_path / "c")
    assert out.returncode == 1
    flat = " ".join(out.stdout.split())  # the table folds long paths
    assert "minimal_body_shape" in flat and "val" in flat and "not read" in flat and "bad.000009.npz" in flat
    assert "problem(s)" in flat and "ours (default: no file)" in flat


def test_normals_option_reaches_the_body_key_only_when_set(tmp_path: Path) -> None:
    """body.normals unset leaves the demo keys as pinned (tests/test_layout.py); set, it changes body and downstream."""
    from pipeline.dag import PIPELINE
    from pipeline.subject import find_subject

    base = {p.stage.name: p.key for p in PIPELINE.plan(find_subject("demo-skirt"), ["shards"])}
    d = yaml.safe_load((ROOT / "manifests" / "demo-skirt.yaml").read_text())
    keys = {}
    for kind in ("vertex", "face"):
        d["body"]["normals"] = kind
        (tmp_path / "demo-skirt.yaml").write_text(yaml.safe_dump(d))
        keys[kind] = {
            p.stage.name: p.key for p in PIPELINE.plan(load_subject(tmp_path / "demo-skirt.yaml"), ["shards"])
        }
    for kind in ("vertex", "face"):  # explicit (even the default value) is a different, recorded choice
        assert all(keys[kind][s] != base[s] for s in ("body", "frames", "shards"))
    assert keys["vertex"]["body"] != keys["face"]["body"]


def test_official_camera_on_the_loaders_axes() -> None:
    """Item 5: the pinhole camera on the Z-up points of the ReSynth loader projects every point where the official
    camera (REFERENCE §3: f 1200 px, c 511.5, R diag(1, -1, -1), t (-0.029, 0.056, 2.739)) puts the original SMPL-X
    point, in every view; demo (anny) subjects keep the orthographic camera."""
    import torch

    from model.eval.cameras import PinholeCamera
    from model.eval.plan import camera_kind

    assert camera_kind("z", "resynth") == "pinhole" and camera_kind("y", None) == "pinhole"
    assert camera_kind("z", "demo") == "orthographic" and camera_kind("z", None) == "orthographic"
    rng = np.random.default_rng(3)
    smplx_pts = rng.uniform([-0.4, -1.2, -0.2], [0.4, 0.6, 0.2], size=(500, 3))  # Y up, facing +Z
    ours = smplx_pts @ A.T  # what the loader stores (Z up, facing -Y)
    cam = PinholeCamera.resynth(1024, up_axis="z")
    r, t = np.diag([1.0, -1.0, -1.0]), np.array([-0.029, 0.056, 2.739])
    for view, yaw in (("front", 0.0), ("back", 180.0), ("left", -90.0), ("right", 90.0)):
        c, s_ = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
        turn = np.array([[c, 0.0, s_], [0.0, 1.0, 0.0], [-s_, 0.0, c]])  # a true rotation about the vertical
        x = (r @ (turn @ smplx_pts.T)).T + t
        expect = np.stack([1200.0 * x[:, 0] / x[:, 2] + 511.5, 1200.0 * x[:, 1] / x[:, 2] + 511.5], axis=1)
        m, b = cam.world_to_camera(view)
        uv, valid = cam.project(torch.as_tensor(ours @ m.T + b))
        assert bool(valid.all())
        np.testing.assert_allclose(uv.numpy(), expect, atol=1e-6, err_msg=view)
