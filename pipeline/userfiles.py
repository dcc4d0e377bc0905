"""Reading user-supplied arrays (npy/npz) with one-line errors that name the file and the field."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.errors import FreeclothError
from pipeline.io import NPY_ERRORS


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())[:200] or type(e).__name__


def _shape_str(shape: Sequence[int | str]) -> str:
    return "(" + ", ".join(str(s) for s in shape) + (",)" if len(shape) == 1 else ")")


def check_array(
    a: np.ndarray, path: Path, field: str, shape: Sequence[int | None], kind: str, shape_text: str | None = None
) -> None:
    """Raise FreeclothError('<path>: <field>: expected <shape> <kind>, got ...') unless `a` has the given rank,
    the given sizes (None = any) and a dtype of `kind` ('f' float, 'i' integer, 'n' number)."""
    expected = shape_text or _shape_str(["*" if s is None else s for s in shape])
    ok_rank = a.ndim == len(shape) and all(s is None or a.shape[k] == s for k, s in enumerate(shape))
    if kind == "f":
        ok_kind = np.issubdtype(a.dtype, np.floating)
    elif kind == "i":
        ok_kind = np.issubdtype(a.dtype, np.integer)
    else:
        ok_kind = np.issubdtype(a.dtype, np.number) and not np.issubdtype(a.dtype, np.complexfloating)
    kind_text = {"f": "float", "i": "int", "n": "numeric"}[kind]
    if not (ok_rank and ok_kind):
        raise FreeclothError(f"{path}: {field}: expected {expected} {kind_text}, got {a.dtype} {a.shape}")


def check_finite(a: np.ndarray, path: Path, field: str) -> None:
    if not np.all(np.isfinite(a)):
        raise FreeclothError(f"{path}: {field}: contains NaN or infinite values")


def load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise FreeclothError(f"{path}: file not found") from None
    except NPY_ERRORS as e:
        raise FreeclothError(f"{path}: not a readable .npy file ({_one_line(e)})") from None


class Npz:
    """An npz opened lazily with allow_pickle=False; `get(key)` reads one member, errors name the file and key."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        try:
            self._z = np.load(self.path, allow_pickle=False)
        except FileNotFoundError:
            raise FreeclothError(f"{self.path}: file not found") from None
        except NPY_ERRORS as e:
            raise FreeclothError(f"{self.path}: not a readable .npz file ({_one_line(e)})") from None
        if not hasattr(self._z, "files"):
            raise FreeclothError(f"{self.path}: expected an .npz archive, got a single array")

    def __enter__(self) -> Npz:
        return self

    def __exit__(self, *exc: object) -> None:
        self._z.close()

    def has(self, key: str) -> bool:
        return key in self._z.files

    def get_str(self, key: str, default: str) -> str:
        """A string member (0-d or 1-element array); `default` when absent, empty or pickled (object dtype)."""
        if key not in self._z.files:
            return default
        try:
            a = np.asarray(self._z[key]).reshape(-1)
        except ValueError:  # an object array would need allow_pickle
            return default
        except NPY_ERRORS as e:
            raise FreeclothError(f"{self.path}: {key}: unreadable ({_one_line(e)})") from None
        return str(a[0]) if len(a) else default

    def get(self, key: str) -> np.ndarray:
        if key not in self._z.files:
            raise FreeclothError(f"{self.path}: missing key '{key}'")
        try:
            return np.asarray(self._z[key])
        except NPY_ERRORS as e:
            raise FreeclothError(f"{self.path}: {key}: unreadable ({_one_line(e)})") from None
