"""FreeCloth's ``cut_map.pkl``, read by a numpy-only unpickler."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import FreeclothError

# --------------------------------------------------------------------------------------------------------------------
# FreeCloth's cut_map.pkl


_PICKLE_ALLOWED: frozenset[tuple[str, str]] = frozenset(
    {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("_codecs", "encode"),
        ("collections", "OrderedDict"),
    }
)


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Resolves only numpy's array/scalar reconstruction (and the codecs/OrderedDict helpers pickles of them use)."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in _PICKLE_ALLOWED:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name}")
        return super().find_class(module, name)


def load_cut_map(path: Path | str, subject: str, n_points: int | None = None) -> np.ndarray:
    """FreeCloth's clothing-cut map for one subject: ``{subject: (N,) labels}`` -> (N,) uint8 in {0, 1, 2}
    (0 unclothed, 1 deformed, 2 generated), ordered as the UV assets' valid pixels (pixel-major).

    Read only when the manifest names the file (resynth.cut_map), with a numpy-only unpickler: a pickle that names
    any other callable is refused. n_points: the body's point count (47,911); a mismatch is an error.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = _NumpyOnlyUnpickler(fh, encoding="latin1").load()
    except FileNotFoundError:
        raise FreeclothError(f"{path}: file not found (resynth.cut_map)") from None
    except pickle.UnpicklingError as e:
        raise FreeclothError(f"{path}: not a plain numpy pickle ({' '.join(str(e).split())})") from None
    except Exception as e:  # a damaged pickle fails in many ways (EOF, MemoryError, LookupError, ...): the file's fault
        why = " ".join(str(e).split())[:200]
        raise FreeclothError(f"{path}: unreadable pickle ({type(e).__name__}: {why})") from None
    if not isinstance(data, dict):
        raise FreeclothError(f"{path}: expected a dict subject -> labels, got {type(data).__name__}")
    if subject not in data:
        known = ", ".join(sorted(str(k) for k in data)[:8]) or "none"
        raise FreeclothError(f"{path}: {subject}: subject not in the cut map (has {known})")
    try:
        raw = np.asarray(data[subject])
    except (ValueError, TypeError):
        raise FreeclothError(f"{path}: {subject}: labels are not an array") from None
    raw = raw.reshape(-1) if raw.ndim == 2 and 1 in raw.shape else raw
    expected = f"({n_points},)" if n_points is not None else "(N,)"
    if raw.ndim != 1 or not np.issubdtype(raw.dtype, np.number) or (n_points is not None and len(raw) != n_points):
        raise FreeclothError(f"{path}: {subject}: expected {expected} labels, got {raw.dtype} {raw.shape}")
    if not np.all(np.isin(raw, (0, 1, 2))):
        raise FreeclothError(f"{path}: {subject}: labels must be 0, 1 or 2")
    return raw.astype(np.uint8)
