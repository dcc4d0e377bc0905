"""Atomic, deterministic file I/O: the ground floor beside `pipeline.errors`, shared by the engine, the body layer,
the sources, the stages, the model and the commands (it imports only the stdlib, yaml, `pipeline.errors` and, inside
the functions that need them, numpy and cv2).

Everything a stage writes goes through here so that (a) nothing half-written is ever visible and (b) the same arrays
give byte-identical files (npz members carry a fixed timestamp; PNGs carry no time chunk).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import sys
import tempfile
import tokenize
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from pipeline.errors import ArtifactError

if TYPE_CHECKING:
    import numpy as np

# numpy is imported by the functions that handle arrays only: the warm path (manifests, keys, JSON) never needs it.

_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
_UMASK = os.umask(0)
os.umask(_UMASK)


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` via a temp file in the same directory, fsync, rename. A failed write (a full disk)
    leaves no temp file and raises the OSError with `path` as its filename (Python's write errors carry none)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp creates 0600; artifacts are ordinary files
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        if e.filename is None:
            raise OSError(e.errno, e.strerror, str(path)) from None
        raise
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: the form that is hashed for artifact keys."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, default=_json_default)


def _json_default(o: Any) -> Any:
    np = sys.modules.get("numpy")  # an array or numpy scalar means numpy is loaded already
    if np is not None and isinstance(o, np.generic):
        return o.item()
    if np is not None and isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ArtifactError(f"{path}: file missing") from None
    except json.JSONDecodeError as e:
        raise ArtifactError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def npz_bytes(arrays: Mapping[str, np.ndarray], compress: bool = True) -> bytes:
    """Serialise arrays as an .npz whose bytes depend only on the arrays (fixed member timestamps)."""
    import numpy as np

    buf = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    # level 1: float data barely compresses further at higher levels, which cost ~2x the time
    with zipfile.ZipFile(buf, "w", compression=method, compresslevel=1 if compress else None) as zf:
        for name in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
            info.compress_type = method
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def save_npz(path: Path, compress: bool = True, **arrays: np.ndarray) -> None:
    """Atomically write a deterministic .npz."""
    atomic_write_bytes(Path(path), npz_bytes(arrays, compress=compress))


# What numpy / zipfile raise for a damaged .npy/.npz (tests/test_fuzz_readers.py found the less obvious ones): a bad
# zip, a damaged header naming an unknown compression method, a corrupt deflate stream, an npy header that no longer
# parses as a Python literal, a size beyond memory.
NPY_ERRORS = (
    zipfile.BadZipFile,
    NotImplementedError,
    zlib.error,
    ValueError,
    OSError,
    EOFError,
    SyntaxError,
    tokenize.TokenError,
    OverflowError,
    MemoryError,
)


def load_npz(path: Path, keys: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Load an .npz fully into memory, checking that `keys` are present; errors name the file and the key."""
    import numpy as np

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise ArtifactError(f"{path}: missing array(s) {', '.join(missing)}")
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ArtifactError(f"{path}: file missing") from None
    except NPY_ERRORS as e:
        raise ArtifactError(f"{path}: unreadable npz ({' '.join(str(e).split())})") from None


def png_bytes(image: np.ndarray) -> bytes:
    """Encode an (H, W) or (H, W, 3|4) uint8 RGB(A) image as PNG (deterministic: no time chunk)."""
    import cv2
    import numpy as np

    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"png_bytes wants uint8, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[..., ::-1]
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[..., [2, 1, 0, 3]]
    ok, enc = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return enc.tobytes()


def save_png(path: Path, image: np.ndarray) -> None:
    """Atomically write an RGB(A) uint8 image as PNG."""
    atomic_write_bytes(Path(path), png_bytes(image))


def load_png(path: Path) -> np.ndarray:
    """Read a PNG as RGB(A) uint8."""
    import cv2
    import numpy as np

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ArtifactError(f"{path}: not a readable image")
    if img.ndim == 3 and img.shape[2] == 3:
        img = img[..., ::-1]
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[..., [2, 1, 0, 3]]
    return np.ascontiguousarray(img)


class DuplicateKeyError(yaml.YAMLError):
    """A YAML mapping names the same key twice; the message is "line N: duplicate key 'k'"."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml's SafeLoader, refusing a key given twice in one mapping."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:  # type: ignore[override]
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # '<<': merged keys may be overridden, by design
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                dup = key in seen
            except TypeError:  # an unhashable key: the default constructor reports it
                break
            if dup:
                k = str(key) if len(str(key)) <= 40 else str(key)[:37] + "..."
                raise DuplicateKeyError(f"line {key_node.start_mark.line + 1}: duplicate key '{k}'")
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def load_yaml(text: str) -> Any:
    """`yaml.safe_load`, except that a key given twice in one mapping is an error (`DuplicateKeyError`) instead of
    the second silently replacing the first (a whole section, for a nested key)."""
    return yaml.load(text, Loader=_UniqueKeyLoader)
