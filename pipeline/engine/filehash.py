"""Content hashes of user-supplied files (SAM models, ReSynth frames, cut maps), remembered across plans and processes:
their content, not their path, enters the artifact keys."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from pipeline.errors import FreeclothError
from pipeline.io import write_json

# Content hashes of user files, remembered per (path, device, inode, size, mtime, ctime): any write changes the
# ctime, which no user tool can set back, so a remembered hash is the file's content hash; a bare `touch` only costs
# a re-hash (the key, being content, stays). `use_hash_memo` keeps them across processes.
_SHA_CACHE: dict[str, list[Any]] = {}
_MEMO: dict[str, Any] = {"path": None, "dirty": False}
HASH_MEMO_FILE = "file-hashes.json"


def use_hash_memo(cache_root: Path) -> None:
    """Remember file hashes in ``<cache_root>/file-hashes.json`` (outside artifacts/: no artifact, never gc'd), so a
    ReSynth subject's thousands of frame files are hashed once, not at every plan."""
    path = Path(cache_root) / HASH_MEMO_FILE
    if _MEMO["path"] == path:
        return
    _MEMO["path"] = path
    try:
        stored = json.loads(path.read_text())
        _SHA_CACHE.update({k: v for k, v in stored.items() if isinstance(v, list) and len(v) == 6})
    except (OSError, ValueError, AttributeError):  # absent or damaged: only a memo
        pass


def save_hash_memo() -> None:
    """Write the remembered hashes back (after a plan that hashed new files); a read-only cache keeps none."""
    if _MEMO["path"] is None or not _MEMO["dirty"]:
        return
    try:
        write_json(_MEMO["path"], _SHA_CACHE)
        _MEMO["dirty"] = False
    except OSError:  # a read-only cache still plans; the hashes are recomputed next time
        pass


def file_sha(p: Path) -> str:
    """sha256 of a user-supplied input file's content (remembered, see `_SHA_CACHE`); a missing or unreadable file is
    a one-line FreeclothError naming it (plan time, before any work)."""
    try:
        st = p.stat()
        name = str(p.resolve())
        ident = [st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns]
        known = _SHA_CACHE.get(name)
        if known is None or known[:5] != ident:
            h = hashlib.sha256()
            with open(p, "rb") as f:
                while b := f.read(1 << 22):
                    h.update(b)
            _SHA_CACHE[name] = [*ident, h.hexdigest()]
            _MEMO["dirty"] = True
    except OSError as e:
        raise FreeclothError(f"{p}: {(e.strerror or 'unreadable').lower()}") from None
    return str(_SHA_CACHE[name][5])
