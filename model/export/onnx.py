"""The trained network of one subject as an ONNX graph (`export_onnx`) and its runtime (`OnnxPredictor`).

The graph is `FreeCloth.predict` for one frame: inputs ``verts_xyz`` (1, V, 3) float32 posed body vertices and
``verts_transform`` (1, V, 3, 4) float32 per-vertex LBS transforms (posed = T @ [canonical, 1]); outputs ``points``
and ``normals`` (1, M, 3) float32 in posed space (M = N_u + N_d + N_g, unit normals) in branch order: the first N_u
points unclothed (0), the next N_d deformed (1), the last N_g generated (2). The counts are the file's
``freecloth.branch_counts`` (`branch_labels` expands them; a constant output cannot be traced). Everything per subject
is folded in as constants: the canonical body and UV body points, the cut map, the learned garment codes, condition
sample set 0 and the PointNet++ grouping (FPS centres, ball-query neighbourhoods, three-NN weights) that
`build_topology` computed on the canonical body. Eval mode: BatchNorm uses its running statistics, no flip. The batch
is fixed at 1 (what animation runs; the grouping's batch broadcasting is traced for B = 1).

Export is the legacy TorchScript tracer (`dynamo=False`): it records the gathers that the model's CPU fast paths
replace (`model.net.surface` switches to them under tracing); `predict` has no data-dependent control flow left.
Before the file is written the graph is run by onnxruntime on held-out frames and compared with torch; the largest
differences, the opset and the onnxruntime / torch versions go into the file's metadata (`read_metadata`).
"""

from __future__ import annotations

import io
import json
import warnings
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from model.net.freecloth import FreeCloth
from pipeline.errors import FreeclothError
from pipeline.io import atomic_write_bytes

__all__ = [
    "DEFAULT_OPSET",
    "INPUTS",
    "MAX_POINT_DIFF_M",
    "OUTPUTS",
    "ExportCheck",
    "OnnxPredictor",
    "branch_labels",
    "export_onnx",
    "onnx_bytes",
    "read_metadata",
]

DEFAULT_OPSET = 17  # ScatterElements(reduction=add) needs >= 16; 17 is the newest the legacy exporter covers fully
INPUTS = ("verts_xyz", "verts_transform")
OUTPUTS = ("points", "normals")
MAX_POINT_DIFF_M = 1e-4  # the largest torch-vs-onnxruntime point difference an export may have (metres)
FORMAT = "1"


class _GraphSoftplus(nn.Module):
    """softplus(x) = relu(x) + log(1 + exp(-|x|)), written out for the graph: onnxruntime's Softplus kernel is a
    scalar loop (measured ~3x slower on CPU than these four vectorised element-wise ops, at the decoder's sizes). The
    same function as torch's Softplus(beta=1, threshold=20) to float rounding (≤ 1e-6 measured)."""

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(x) + torch.log(torch.exp(-x.abs()) + 1.0)


@contextmanager
def _graph_activations(model: nn.Module) -> Iterator[None]:
    """Swap every default nn.Softplus of `model` for `_GraphSoftplus` while tracing (restored afterwards)."""
    swapped: list[tuple[nn.Module, str, nn.Module]] = []
    for parent in model.modules():
        for name, child in parent.named_children():
            if isinstance(child, nn.Softplus) and child.beta == 1 and child.threshold == 20:
                swapped.append((parent, name, child))
                setattr(parent, name, _GraphSoftplus())
    try:
        yield
    finally:
        for parent, name, child in swapped:
            setattr(parent, name, child)


class _PredictGraph(nn.Module):
    """`FreeCloth.forward` in eval mode as the traced function: (verts (1, V, 3), transform (1, V, 3, 4)) →
    (points (1, M, 3), normals (1, M, 3))."""

    def __init__(self, model: FreeCloth) -> None:
        super().__init__()
        self.model = model

    def forward(self, verts_xyz: Tensor, verts_transform: Tensor) -> tuple[Tensor, Tensor]:
        out = self.model(verts_xyz, verts_transform)
        return out.points, out.normals


@dataclass(frozen=True)
class ExportCheck:
    """torch vs onnxruntime on the check frames: frames (their ids), max_abs_diff_points_m (metres),
    max_abs_diff_normals."""

    frames: list[int]
    max_abs_diff_points_m: float
    max_abs_diff_normals: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "max_abs_diff_points_m": self.max_abs_diff_points_m,
            "max_abs_diff_normals": self.max_abs_diff_normals,
        }


def _as_input(verts: np.ndarray | Tensor, transform: np.ndarray | Tensor) -> tuple[np.ndarray, np.ndarray]:
    """One frame as the graph's inputs: verts (V, 3) → (1, V, 3), transform (V, 3|4, 4) → (1, V, 3, 4), float32."""
    v = verts.detach().cpu().numpy() if isinstance(verts, Tensor) else np.asarray(verts)
    t = transform.detach().cpu().numpy() if isinstance(transform, Tensor) else np.asarray(transform)
    return (
        np.ascontiguousarray(v, np.float32)[None],
        np.ascontiguousarray(t[:, :3, :], np.float32)[None],
    )


def onnx_bytes(model: FreeCloth, verts: np.ndarray, transform: np.ndarray, opset: int = DEFAULT_OPSET) -> bytes:
    """The serialised graph of `model` (see the module docstring), traced on one frame: verts (V, 3), transform
    (V, 3|4, 4). Deterministic: the same model and opset give the same bytes."""
    v, t = _as_input(verts, transform)
    dev = next(model.parameters()).device
    was_training = model.training
    model.eval()
    buf = io.BytesIO()
    try:
        # the tracer's notes on shape checks are moot: the shapes are fixed for one subject
        with torch.no_grad(), warnings.catch_warnings(), _graph_activations(model):
            warnings.simplefilter("ignore")
            torch.onnx.export(
                _PredictGraph(model),
                (torch.from_numpy(v).to(dev), torch.from_numpy(t).to(dev)),
                buf,
                dynamo=False,
                opset_version=opset,
                input_names=list(INPUTS),
                output_names=list(OUTPUTS),
                do_constant_folding=True,
            )
    finally:
        model.train(was_training)
    return buf.getvalue()


def _session(source: bytes | Path | str, device: str = "cpu", threads: int | None = 1) -> Any:
    """An onnxruntime session: the CUDA provider when `device` is "cuda" or "auto" and onnxruntime has it, else CPU;
    `threads` intra-op threads (None: onnxruntime's default)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads is not None:
        opts.intra_op_num_threads = max(1, int(threads))
        opts.inter_op_num_threads = 1
    providers = ["CPUExecutionProvider"]
    if device in ("cuda", "auto") and "CUDAExecutionProvider" in ort.get_available_providers():
        providers.insert(0, "CUDAExecutionProvider")
    data = source if isinstance(source, bytes) else str(source)
    return ort.InferenceSession(data, opts, providers=providers)


def _with_metadata(blob: bytes, meta: Mapping[str, Any]) -> bytes:
    """The model bytes with `meta` (str values; others as JSON) as ``metadata_props`` and a doc string."""
    import onnx

    proto = onnx.load_from_string(blob)
    del proto.metadata_props[:]
    for k in sorted(meta):
        v = meta[k]
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v if isinstance(v, str) else json.dumps(v, sort_keys=True)
    proto.doc_string = (
        "freecloth: FreeCloth.predict for one subject. Inputs verts_xyz (1, V, 3) float32 posed body vertices, "
        "verts_transform (1, V, 3, 4) float32 per-vertex LBS transforms; outputs points, normals (1, M, 3) float32 "
        "(posed space, metres), in branch order: unclothed, deformed, generated (counts: freecloth.branch_counts)."
    )
    return proto.SerializeToString()


def check_session(session: Any, model: FreeCloth, frames: Sequence[tuple[int, np.ndarray, np.ndarray]]) -> ExportCheck:
    """Run `session` and `model.predict` on `frames` [(frame id, verts (V, 3), transform (V, 3|4, 4))] and compare:
    the largest absolute differences of points (m) and normals."""
    dp, dn = 0.0, 0.0
    for _, verts, transform in frames:
        v, t = _as_input(verts, transform)
        dev = next(model.parameters()).device
        ref = model.predict(torch.from_numpy(v).to(dev), torch.from_numpy(t).to(dev))
        pts, nrm = session.run(list(OUTPUTS), {INPUTS[0]: v, INPUTS[1]: t})
        dp = max(dp, float(np.abs(pts - ref.points.cpu().numpy()).max()))
        dn = max(dn, float(np.abs(nrm - ref.normals.cpu().numpy()).max()))
    return ExportCheck([int(f[0]) for f in frames], dp, dn)


def export_onnx(
    model: FreeCloth,
    path: Path | str,
    frames: Sequence[tuple[int, np.ndarray, np.ndarray]],
    metadata: Mapping[str, Any] | None = None,
    opset: int = DEFAULT_OPSET,
    tolerance_m: float = MAX_POINT_DIFF_M,
) -> tuple[ExportCheck, dict[str, str]]:
    """Trace `model` on the first of `frames` [(frame id, verts (V, 3), transform (V, 3|4, 4))], check the graph
    with onnxruntime against torch on all of them, add the metadata and write `path` atomically.

    metadata: extra ``freecloth.*`` entries (subject, run, step, ...). A point difference above `tolerance_m` (or
    a NaN) writes nothing and raises `FreeclothError` with the figures.
    Returns (the check, the metadata written)."""
    import onnxruntime as ort

    if not frames:
        raise ValueError("export_onnx needs at least one check frame")
    blob = onnx_bytes(model, frames[0][1], frames[0][2], opset)
    check = check_session(_session(blob), model, frames)
    if not check.max_abs_diff_points_m <= tolerance_m:
        raise FreeclothError(
            f"{path}: onnxruntime differs from torch by {check.max_abs_diff_points_m:.3g} m "
            f"(limit {tolerance_m:g} m); nothing written"
        )
    meta = {
        "freecloth.format": FORMAT,
        "freecloth.inputs": "verts_xyz (1, V, 3) float32; verts_transform (1, V, 3, 4) float32",
        "freecloth.outputs": "points (1, M, 3) float32; normals (1, M, 3) float32; branch order (branch_counts)",
        "freecloth.n_vertices": str(model.n_vertices),
        "freecloth.branch_counts": model.branch_counts(),
        "freecloth.check": check.as_dict(),
        "opset": str(opset),
        "onnxruntime_version": ort.__version__,
        "torch_version": torch.__version__.split("+")[0],
        **{f"freecloth.{k}": v for k, v in (metadata or {}).items()},
    }
    meta = {k: v if isinstance(v, str) else json.dumps(v, sort_keys=True) for k, v in meta.items()}
    atomic_write_bytes(Path(path), _with_metadata(blob, meta))
    return check, meta


def read_metadata(path: Path | str) -> dict[str, str]:
    """The ``metadata_props`` of an ONNX file (without loading its weights into a session); a file that is not an
    ONNX model is a one-line `FreeclothError`."""
    import onnx

    p = Path(path)
    if not p.is_file():
        raise FreeclothError(f"{p}: ONNX file not found")
    try:
        proto = onnx.load(str(p), load_external_data=False)
    except Exception as e:  # onnx raises DecodeError / ValueError subclasses depending on the damage
        raise FreeclothError(f"{p}: not an ONNX model ({type(e).__name__})") from None
    return {e.key: e.value for e in proto.metadata_props}


class OnnxPredictor:
    """A freecloth ONNX file run by onnxruntime: predictor(verts (V, 3), transform (V, 3|4, 4)) → (points (M, 3),
    normals (M, 3)) float32; `branch` (M,) int64 (from the metadata). The file must be a freecloth export
    (``freecloth.format``) for a body of `n_vertices` vertices (when given): else a one-line `FreeclothError`."""

    def __init__(
        self, path: Path | str, n_vertices: int | None = None, device: str = "cpu", threads: int | None = 1
    ) -> None:
        self.path = Path(path)
        self.metadata = read_metadata(self.path)
        if self.metadata.get("freecloth.format") != FORMAT:
            raise FreeclothError(f"{self.path}: freecloth.format: not a freecloth ONNX export (freecloth export-onnx)")
        nv = int(self.metadata.get("freecloth.n_vertices", "-1"))
        if n_vertices is not None and nv != n_vertices:
            raise FreeclothError(f"{self.path}: freecloth.n_vertices: {nv}, the subject's body has {n_vertices}")
        self.session = _session(self.path, device, threads)
        self.providers = list(self.session.get_providers())
        self.branch = branch_labels(self.metadata, self.path)

    def __call__(self, verts: np.ndarray, transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v, t = _as_input(verts, transform)
        pts, nrm = self.session.run(list(OUTPUTS), {INPUTS[0]: v, INPUTS[1]: t})
        return pts[0], nrm[0]


def branch_labels(metadata: Mapping[str, str], source: Path | str = "ONNX file") -> np.ndarray:
    """(M,) int64 branch code of every output point from ``freecloth.branch_counts`` (branch order)."""
    try:
        counts = json.loads(metadata["freecloth.branch_counts"])
        sizes = [int(counts[name]) for name in ("unclothed", "deformed", "generated")]
    except (KeyError, ValueError, TypeError):
        raise FreeclothError(f"{source}: freecloth.branch_counts: missing or malformed") from None
    return np.repeat(np.arange(3, dtype=np.int64), sizes)
