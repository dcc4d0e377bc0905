"""Folders freecloth writes outside its cache (an export, a training run): what in them freecloth can prove it wrote.

Such a folder carries a marker file naming what wrote it and the files it wrote. freecloth replaces or removes only
files its marker lists (and, where the marker records it, only with the size and hash it wrote); anything else in the
folder is the user's and is never touched: the command refuses, naming those files (`foreign_line`).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from pipeline.engine.tmpnames import HOST, alive, parse_tmp_name


def tree(root: Path) -> tuple[list[str], list[str], list[str]]:
    """(regular files, directories, anything else: links, sockets, ...) under `root`, as sorted relative POSIX paths;
    symlinks are never followed."""
    files: list[str] = []
    dirs: list[str] = []
    other: list[str] = []
    for dirpath, dirnames, filenames in os.walk(root):
        base = Path(dirpath)
        for d in list(dirnames):
            p = base / d
            rel = p.relative_to(root).as_posix()
            if p.is_symlink():
                other.append(rel)
                dirnames.remove(d)
            else:
                dirs.append(rel)
        for f in filenames:
            p = base / f
            rel = p.relative_to(root).as_posix()
            (files if p.is_file() and not p.is_symlink() else other).append(rel)
    return sorted(files), sorted(dirs), sorted(other)


def foreign(root: Path, owned: Iterable[str]) -> list[str]:
    """What under `root` is not in `owned` (relative file paths; the folders above them count as owned too)."""
    owned = set(owned)
    parents = {p for f in owned for p in (Path(f).parents) if str(p) != "."}
    owned_dirs = {p.as_posix() for p in parents}
    files, dirs, other = tree(root)
    out = [f for f in files if f not in owned] + [o for o in other]
    out += [d + "/" for d in dirs if d not in owned_dirs and not any(f.startswith(d + "/") for f in out)]
    return sorted(out)


def names_line(names: list[str], limit: int = 5, width: int = 60) -> str:
    """'a, b, c and 4 more' (each name cut to `width` characters): short enough for one error line."""
    cut = [n if len(n) <= width else n[: width - 3] + "..." for n in names[:limit]]
    more = f" and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(cut) + more


def dead_writer(name: str) -> bool:
    """Whether the temp name `name` (`pipeline.engine.tmpnames.tmp_name` form) was written by a process of this host
    that is gone."""
    host, pid = parse_tmp_name(name)
    return host == HOST and pid is not None and not alive(pid)
