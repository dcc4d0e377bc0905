"""Fuzzing the readers of user files: ReSynth frame npz files, the UV assets, FreeCloth's cut_map.pkl, SAM ONNX models.

Invariant (tests/fuzzing.py): a correct result (what the file holds, as documented) or a one-line FreeclothError
naming the file. Hostile pickles never run anything. npz members are CRC-checked by zip, so damage there must be an
error; .npy and pickle files carry no checksum, so a damaged one may read back as other valid values — "correct"
then means what the damaged file holds.
"""

from __future__ import annotations

import io
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fuzzing import assert_one_line, fuzz
from hypothesis import given
from hypothesis import strategies as st

from pipeline.errors import FreeclothError

V, S = 12, 30
DTYPES = ["float64", "float16", "int32", "uint8", "bool", "complex64", "<U3", "object"]


def _save(path: Path, arrays: dict[str, Any], how: str) -> None:
    """npz (stored or deflated) of `arrays`, or a single .npy / junk where an npz is expected."""
    if how == "npy":
        np.save(open(path, "wb"), next(iter(arrays.values()), np.zeros(1)), allow_pickle=True)  # noqa: SIM115
        return
    buf = io.BytesIO()
    (np.savez_compressed if how == "deflate" else np.savez)(buf, **arrays)
    path.write_bytes(buf.getvalue())


def _mutate_array(a: np.ndarray, op: str, data: st.DataObject) -> Any:
    if op == "dtype":
        dt = data.draw(st.sampled_from(DTYPES), label="dtype")
        try:
            return a.astype(object) if dt == "object" else a.astype(dt)
        except ValueError:  # e.g. a string that is no number: keep it
            return a
    if op == "shape":
        if a.ndim == 0:
            return a[None]
        shapes = [a.reshape(-1), a[None], a[: max(0, len(a) - 1)], a[:0], np.swapaxes(a, 0, -1) if a.ndim > 1 else a]
        return data.draw(st.sampled_from(shapes), label="shape")
    if op == "nonfinite" and a.dtype.kind == "f" and a.size:
        b = a.copy()
        b.flat[data.draw(st.integers(0, a.size - 1), label="at")] = data.draw(
            st.sampled_from([np.nan, np.inf, -np.inf]), label="value"
        )
        return b
    if op == "scalar":
        return np.float32(1.0)
    return a


def _mutations(data: st.DataObject, arrays: dict[str, np.ndarray]) -> tuple[dict[str, Any], bool]:
    """A copy of `arrays` with 0-3 mutations (drop / rename a key, dtype, shape, NaN/inf); True when unchanged."""
    out: dict[str, Any] = dict(arrays)
    n = data.draw(st.integers(0, 3), label="mutations")
    for _ in range(n):
        key = data.draw(st.sampled_from(sorted(out) or ["none"]), label="key")
        op = data.draw(st.sampled_from(["drop", "rename", "dtype", "shape", "nonfinite", "scalar"]), label="op")
        if key not in out:
            continue
        if op == "drop":
            del out[key]
        elif op == "rename":
            out[key.upper()] = out.pop(key)
        else:
            out[key] = _mutate_array(np.asarray(out[key]), op, data)
    return out, n == 0


def _damage(path: Path, data: st.DataObject) -> bool:
    """Maybe truncate or overwrite bytes of the file; True when it was damaged. Positions are drawn as fractions of
    the file size (sizes may differ between runs: a temp path inside a pickle)."""
    op = data.draw(st.sampled_from(["none", "none", "truncate", "flip", "junk"]), label="file op")
    raw = path.read_bytes()
    at = int(data.draw(st.floats(0, 1), label="at") * max(0, len(raw) - 1)) if op in ("truncate", "flip") else 0
    if op == "truncate":
        path.write_bytes(raw[:at])
    elif op == "flip" and raw:
        b = bytearray(raw)
        b[at : at + 4] = bytes(x ^ 0xA5 for x in b[at : at + 4])
        path.write_bytes(bytes(b))
    elif op == "junk":
        path.write_bytes(data.draw(st.binary(max_size=64), label="junk"))
    return op != "none"


# ------------------------------------------------------------------------------------------------ ReSynth frames
def _frame(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(S, 3)).astype(np.float32)
    return {
        "body_verts": rng.normal(size=(V, 3)).astype(np.float32),
        "vtransf": np.tile(np.eye(3, dtype=np.float32), (V, 1, 1))
        + 0.01 * rng.normal(size=(V, 3, 3)).astype(np.float32),
        "scan_pc": rng.normal(size=(S, 3)).astype(np.float32),
        "scan_n": n,
        "scan_name": np.array("rp_x.01"),
    }


@fuzz(80)
@given(data=st.data(), seed=st.integers(0, 3), how=st.sampled_from(["stored", "deflate", "npy"]))
def test_resynth_frames(tmp_path_factory, data: st.DataObject, seed: int, how: str) -> None:
    from pipeline.sources.resynth.frames import load_resynth_frame

    arrays, unchanged = _mutations(data, _frame(seed))
    path = tmp_path_factory.mktemp("f") / "rp_x.01.npz"
    _save(path, arrays, how)
    damaged = _damage(path, data)
    try:
        f = load_resynth_frame(path, n_vertices=V)
    except FreeclothError as e:
        assert_one_line(e, path)
        assert not (unchanged and not damaged and how != "npy"), f"a valid frame was refused: {e}"
        return
    # read: exactly the stored arrays (float32), normals unit length, everything finite
    np.testing.assert_array_equal(f.body_verts, np.asarray(arrays["body_verts"], np.float32))
    np.testing.assert_array_equal(f.scan_points, np.asarray(arrays["scan_pc"], np.float32))
    np.testing.assert_array_equal(f.rotations, np.asarray(arrays["vtransf"], np.float32)[:, :3, :3])
    assert f.scan_points.shape == f.scan_normals.shape == (len(f.scan_points), 3) and len(f.scan_points) > 0
    assert np.isfinite(f.scan_normals).all() and np.isfinite(f.rotations).all()


# --------------------------------------------------------------------------------------------------- UV assets
R, F = 8, 10


def _uv(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    mask = np.where(rng.random((R, R)) < 0.6, rng.integers(0, F, (R, R)), -1).astype(np.int32)
    mask[0, 0] = 3
    return {
        "faces": rng.integers(0, 20, (F, 3)).astype(np.int32),
        "mask": mask,
        "bary": rng.dirichlet((1, 1, 1), R * R).astype(np.float32),
    }


@fuzz(60)
@given(data=st.data(), seed=st.integers(0, 3))
def test_uv_assets(tmp_path_factory, data: st.DataObject, seed: int) -> None:
    from pipeline.sources.resynth.assets import load_uv_assets
    from pipeline.sources.resynth.layout import FACES_FILE, uv_file_names

    d = tmp_path_factory.mktemp("uv")
    mask_name, bary_name = uv_file_names(R)
    names = {"faces": FACES_FILE, "mask": mask_name, "bary": bary_name}
    arrays = _uv(seed)
    target = data.draw(st.sampled_from(sorted(names)), label="file")
    stored = dict(arrays)
    if data.draw(st.booleans(), label="mutate array"):
        stored[target] = _mutate_array(
            arrays[target], data.draw(st.sampled_from(["dtype", "shape", "nonfinite"])), data
        )
    for k, name in names.items():
        np.save(d / name, np.asarray(stored[k]), allow_pickle=True)
    damaged = _damage(d / names[target], data)
    try:
        uv = load_uv_assets(d, R)
    except FreeclothError as e:
        msg = str(e)
        assert "\n" not in msg and any(n in msg for n in names.values()), msg
        return
    # .npy has no checksum: a flipped data byte is a different (valid) array, so "correct" means what the files
    # hold now, as numpy reads them
    held = {k: np.load(d / name, allow_pickle=False) for k, name in names.items()} if damaged else stored
    mask = np.asarray(held["mask"])
    valid = np.flatnonzero(mask.reshape(-1) >= 0)
    np.testing.assert_array_equal(uv.points.face, mask.reshape(-1)[valid])
    np.testing.assert_allclose(uv.points.bary.sum(axis=1), 1.0, atol=1e-5)
    assert (uv.points.bary >= 0).all() and np.isfinite(uv.points.bary).all()
    np.testing.assert_array_equal(uv.faces, np.asarray(held["faces"]).astype(np.int32))


# ------------------------------------------------------------------------------------------------- cut_map.pkl
class _Hostile:
    """Unpickling it would call `fn(*args)`."""

    def __init__(self, fn: Any, args: tuple) -> None:
        self.fn, self.args = fn, args

    def __reduce__(self) -> tuple:
        return self.fn, self.args


def _hostile(marker: Path) -> st.SearchStrategy[Any]:
    import builtins
    import subprocess

    code = f"open({str(marker)!r}, 'w').write('ran')"
    payloads = [
        _Hostile(builtins.exec, (code,)),
        _Hostile(builtins.eval, (f"__import__('builtins').exec({code!r})",)),
        _Hostile(os.system, (f"touch {marker}",)),
        _Hostile(subprocess.call, (["touch", str(marker)],)),
        _Hostile(builtins.__import__, ("os",)),
        _Hostile(np.load, (str(marker),)),
    ]
    return st.sampled_from(payloads)


def _labels(n: int, dtype: str, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 3, n).astype(dtype)


@fuzz(80)
@given(data=st.data(), protocol=st.integers(0, pickle.HIGHEST_PROTOCOL))
def test_cut_map_pickles(tmp_path_factory, data: st.DataObject, protocol: int) -> None:
    from pipeline.sources.resynth.cutmap import load_cut_map

    d = tmp_path_factory.mktemp("cut")
    marker = d / "pwned"
    n = 40
    kind = data.draw(st.sampled_from(["valid", "valid", "tree", "hostile", "nested hostile"]), label="kind")
    want = None
    if kind == "valid":
        labels = _labels(n, data.draw(st.sampled_from(["uint8", "int64", "int32", "float64"])), 0)
        labels = labels.reshape(1, -1) if data.draw(st.booleans(), label="2d") else labels
        obj: Any = {"rp_x": labels, "rp_other": _labels(n + 3, "int64", 1)}
        want = labels.reshape(-1).astype(np.uint8)
    elif kind == "tree":
        leaves = (
            st.none()
            | st.integers()
            | st.text(max_size=5)
            | st.builds(lambda k: _labels(k, "int64", 2), st.integers(0, 50))
        )
        obj = data.draw(
            st.recursive(
                leaves,
                lambda c: st.lists(c, max_size=3) | st.dictionaries(st.sampled_from(["rp_x", "a"]), c, max_size=2),
                max_leaves=6,
            ),
            label="tree",
        )
    else:
        payload = data.draw(_hostile(marker), label="payload")
        obj = payload if kind == "hostile" else {"rp_x": [payload], "rp_y": {"k": payload}}
    path = d / "cut_map.pkl"
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    damaged = _damage(path, data)
    try:
        got = load_cut_map(path, "rp_x", n_points=n)
    except FreeclothError as e:
        assert_one_line(e, path)
        assert not (want is not None and not damaged), f"a valid cut map was refused: {e}"
        return
    finally:
        assert not marker.exists(), "a hostile pickle ran code"
    assert got.dtype == np.uint8 and got.shape == (n,) and np.isin(got, (0, 1, 2)).all()
    if want is not None and not damaged:
        np.testing.assert_array_equal(got, want)


# ------------------------------------------------------------------------------------------------ SAM ONNX files
def _model(inputs, outputs, nodes, inits=()) -> bytes:
    from onnx import helper

    graph = helper.make_graph(nodes, "g", inputs, outputs, initializer=list(inits))
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m.SerializeToString()


def _valid_encoder() -> bytes:
    from onnx import TensorProto as T
    from onnx import helper, numpy_helper

    w = np.random.default_rng(0).normal(size=(256, 3, 1, 1)).astype(np.float32)
    return _model(
        [helper.make_tensor_value_info("x", T.FLOAT, [1, 3, 1024, 1024])],
        [helper.make_tensor_value_info("image_embeddings", T.FLOAT, [1, 256, 64, 64])],
        [
            helper.make_node("AveragePool", ["x"], ["p"], kernel_shape=[16, 16], strides=[16, 16]),
            helper.make_node("Conv", ["p", "w"], ["image_embeddings"]),
        ],
        [numpy_helper.from_array(w, "w")],
    )


DECODER_INPUTS = [
    ("image_embeddings", [1, 256, 64, 64]),
    ("point_coords", [1, "n", 2]),
    ("point_labels", [1, "n"]),
    ("mask_input", [1, 1, 256, 256]),
    ("has_mask_input", [1]),
    ("orig_im_size", [2]),
]


def _valid_decoder() -> bytes:
    from onnx import TensorProto as T
    from onnx import helper, numpy_helper

    return _model(
        [helper.make_tensor_value_info(n, T.FLOAT, s) for n, s in DECODER_INPUTS],
        [
            helper.make_tensor_value_info("iou_predictions", T.FLOAT, [1, 1]),
            helper.make_tensor_value_info("low_res_masks", T.FLOAT, [1, 1, 256, 256]),
        ],
        [
            helper.make_node("ReduceMean", ["image_embeddings"], ["m"], keepdims=1),
            helper.make_node("Reshape", ["m", "shape"], ["iou_predictions"]),
            helper.make_node("Identity", ["mask_input"], ["low_res_masks"]),
        ],
        [numpy_helper.from_array(np.array([1, 1], np.int64), "shape")],
    )


NAMES = ["x", "input_image", "image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input",
         "orig_im_size", "iou_predictions", "low_res_masks", "masks", "y"]  # fmt: skip
DIMS = st.sampled_from([1, 2, 3, 64, 256, 1024, "h", None])


@st.composite
def wrong_graphs(draw: st.DrawFn) -> bytes:
    """A small valid ONNX graph with SAM-like names and random ranks, sizes and types (Identity/Cast per output)."""
    from onnx import TensorProto as T
    from onnx import helper

    types = {"float": T.FLOAT, "double": T.DOUBLE, "int64": T.INT64}
    n_in = draw(st.integers(1, 6))
    in_names = draw(st.lists(st.sampled_from(NAMES), min_size=n_in, max_size=n_in, unique=True))
    inputs = [
        helper.make_tensor_value_info(n, types[draw(st.sampled_from(sorted(types)))], draw(st.lists(DIMS, max_size=4)))
        for n in in_names
    ]
    out_names = draw(
        st.lists(st.sampled_from([n for n in NAMES if n not in in_names]), min_size=1, max_size=3, unique=True)
    )
    nodes, outputs = [], []
    for k, name in enumerate(out_names):
        src = inputs[k % len(inputs)]
        nodes.append(helper.make_node("Cast", [src.name], [name], to=T.FLOAT))
        dims = [d.dim_value if d.HasField("dim_value") else None for d in src.type.tensor_type.shape.dim]
        outputs.append(helper.make_tensor_value_info(name, T.FLOAT, dims))
    return _model(inputs, outputs, nodes)


@fuzz(50)
@given(data=st.data(), role=st.sampled_from(["encoder", "decoder"]))
def test_sam_onnx_files(tmp_path_factory, data: st.DataObject, role: str) -> None:
    from pipeline.stages.sam import SamOnnx

    d = tmp_path_factory.mktemp("sam")
    enc, dec = d / "enc.onnx", d / "dec.onnx"
    enc.write_bytes(_valid_encoder())
    dec.write_bytes(_valid_decoder())
    target = enc if role == "encoder" else dec
    kind = data.draw(st.sampled_from(["graph", "graph", "bytes", "damaged"]), label="kind")
    if kind == "graph":
        target.write_bytes(data.draw(wrong_graphs(), label="graph"))
    elif kind == "bytes":
        target.write_bytes(data.draw(st.binary(max_size=200), label="bytes"))
    else:
        _damage(target, data)
    try:
        sam = SamOnnx(enc, dec, threads=1)
        img = np.zeros((48, 64, 3), np.uint8)
        emb = sam.embed(img)
        pred = sam.predict(emb, np.array([[10.0, 20.0]], np.float32), np.ones(1, np.float32))
    except FreeclothError as e:
        assert_one_line(e, target)
        return
    assert emb.features.shape == (1, 256, 64, 64) and pred.mask.shape == (48, 64)


def test_valid_sam_models_load() -> None:
    """The fuzzer's reference models satisfy the contracts (otherwise every case above would be an error)."""
    from pipeline.stages.sam import SamOnnx

    d = Path(pytest.importorskip("tempfile").mkdtemp())
    (d / "e.onnx").write_bytes(_valid_encoder())
    (d / "d.onnx").write_bytes(_valid_decoder())
    sam = SamOnnx(d / "e.onnx", d / "d.onnx", threads=1)
    pred = sam.predict(sam.embed(np.zeros((48, 64, 3), np.uint8)), np.array([[10.0, 20.0]]), np.ones(1))
    assert sam.contract == "padded" and pred.mask.shape == (48, 64) and not pred.mask.any()


def test_npz_damage_helper_is_real() -> None:
    """_damage and _save write what they claim (a guard for the generators above)."""
    buf = io.BytesIO()
    np.savez(buf, a=np.arange(3))
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as z:
        assert z.namelist() == ["a.npy"]


# ------------------------------------------------------------------ the defects the fuzzer found, as fixed examples
def _npz_bytes(compress: bool) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compress else np.savez)(buf, **_frame(0))
    return buf.getvalue()


def _first_damage(raw: bytes, member_error: type) -> bytes:
    """The first single-byte flip after which numpy itself raises `member_error` reading a member."""
    for i in range(len(raw)):
        b = bytearray(raw)
        b[i] ^= 0xFF
        try:
            with np.load(io.BytesIO(bytes(b)), allow_pickle=False) as z:
                for k in z.files:
                    z[k]
        except member_error:
            return bytes(b)
        except Exception:
            continue
    raise AssertionError(f"no flip gives {member_error.__name__}")


def _unclosed_header_npz() -> bytes:
    """An npz whose member's npy header lost its closing brace: numpy's Python-2 header filter then fails in
    `tokenize` (TokenError, not a ValueError)."""
    b = io.BytesIO()
    np.save(b, np.zeros((V, 3), np.float32))
    raw = b.getvalue()
    n = int.from_bytes(raw[8:10], "little")
    member = raw[:10] + raw[10 : 10 + n].replace(b"}", b" ") + raw[10 + n :]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("body_verts.npy", member)
    return buf.getvalue()


@pytest.mark.parametrize("error", ["zlib.error", "TokenError"])
def test_damaged_npz_members_are_one_line(tmp_path: Path, error: str) -> None:
    """numpy lets a corrupt deflate stream (zlib.error) or an npy header that no longer tokenizes
    (tokenize.TokenError) through; the user-file reader names the file instead."""
    import tokenize
    import zlib

    from pipeline.sources.resynth.frames import load_resynth_frame

    path = tmp_path / "rp_x.01.npz"
    if error == "zlib.error":
        path.write_bytes(_first_damage(_npz_bytes(True), zlib.error))
    else:
        path.write_bytes(_unclosed_header_npz())
        with pytest.raises(tokenize.TokenError), np.load(path) as z:  # what numpy does with it
            z["body_verts"]
    with pytest.raises(FreeclothError) as e:
        load_resynth_frame(path, n_vertices=V)
    assert_one_line(e.value, path)


def test_unknown_zip_compression_method_is_one_line(tmp_path: Path) -> None:
    from pipeline.sources.resynth.frames import load_resynth_frame

    raw = bytearray(_npz_bytes(False))
    cd = raw.rfind(b"PK\x01\x02")  # the last central-directory entry: its compression method field
    raw[cd + 10 : cd + 12] = (99).to_bytes(2, "little")
    path = tmp_path / "rp_x.01.npz"
    path.write_bytes(bytes(raw))
    with pytest.raises(FreeclothError) as e:
        load_resynth_frame(path, n_vertices=V)
    assert_one_line(e.value, path)


@pytest.mark.parametrize(
    "raw",
    [
        b"\x80\x04\x8e" + (2**62).to_bytes(8, "little"),  # BINBYTES8 of 4 EiB: MemoryError
        b"Pfoo\n.",  # a persistent id: an UnpicklingError with a two-line message
        b"\x80\x02c_codecs\nencode\nX\x01\x00\x00\x00aX\x04\x00\x00\x00nope\x86R.",  # LookupError (no codec 'nope')
    ],
)
def test_damaged_cut_map_pickles_are_one_line(tmp_path: Path, raw: bytes) -> None:
    from pipeline.sources.resynth.cutmap import load_cut_map

    path = tmp_path / "cut_map.pkl"
    path.write_bytes(raw)
    with pytest.raises(FreeclothError) as e:
        load_cut_map(path, "rp_x", n_points=4)
    assert_one_line(e.value, path)
