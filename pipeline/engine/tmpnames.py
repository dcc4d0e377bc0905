"""Names of the cache's temp folders, and whether their writer is still alive.

A stage writes into ``<cache>/tmp/<name>/`` before the atomic rename; a name records who writes it, so a later run
can tell a crashed writer's folder (to remove) from a live one's (to leave). On a cluster's shared cache a pid alone
says nothing (another node's pid 1234 is not ours), so names carry the host too and only this host's pids are
checked."""

from __future__ import annotations

import os
import re
import socket
import uuid

HOST = re.sub(r"[^A-Za-z0-9.]", "_", socket.gethostname()) or "host"
FOREIGN_TMP_STALE_S = 24 * 3600.0


def tmp_name(prefix: str) -> str:
    """'<prefix>-@<host>-<pid>-<8 hex>' (the prefix may hold '-'; the '@' marks the host)."""
    return f"{prefix}-@{HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def parse_tmp_name(name: str) -> tuple[str | None, int | None]:
    """(host, pid) of a `tmp_name`; host None for the pre-host form '<prefix>-<pid>-<hex>', pid None when the name
    carries none."""
    parts = name.split("-")
    if len(parts) < 3 or not parts[-2].isdigit():
        return None, None
    host = parts[-3][1:] if parts[-3].startswith("@") else None
    return host, int(parts[-2])


def alive(pid: int) -> bool:
    """Is process `pid` of this host alive (a pid we may not signal counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
