"""User-facing errors: the CLI prints their message as one line and exits 1 (no traceback)."""

from __future__ import annotations


class FreeclothError(Exception):
    """An error caused by the user's input or environment, with a message that names the file and field."""


class ManifestError(FreeclothError):
    """A subject manifest is invalid: message is '<file>: <field>: <problem>'."""


class ArtifactError(FreeclothError):
    """A cached artifact is missing, corrupt or of an old schema."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised the way Ctrl-C raises KeyboardInterrupt, so that every cleanup path (temp folders, locks,
    checkpoint on interrupt) runs for both."""


_LAST: list[KeyboardInterrupt] = []  # the latest interrupt raised by a signal (the CLI reports it: `last_interrupt`)


def interrupt(signum: int) -> KeyboardInterrupt:
    """The exception for signal `signum` (SIGTERM: `Terminated`, else KeyboardInterrupt), remembered for the CLI,
    whose framework turns a KeyboardInterrupt into an exit code (the notes added on the way out stay on it)."""
    import signal

    exc = Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
    _LAST[:] = [exc]
    return exc


def last_interrupt() -> KeyboardInterrupt | None:
    return _LAST[-1] if _LAST else None


NOTE = "freecloth_note"  # attribute of an interrupt exception: {"what", "kept", "next"} (`interrupt_note`)


def interrupt_note(exc: BaseException, **fields: str) -> BaseException:
    """Add what an interrupt stopped (`what`), what it left (`kept`) and the command to go on (`next`) to `exc`; the
    innermost caller knows best, so fields already set stay."""
    note = getattr(exc, NOTE, None) or {}
    for k, v in fields.items():
        note.setdefault(k, v)
    setattr(exc, NOTE, note)
    return exc


def interrupt_line(exc: BaseException) -> str:
    """The one line printed for Ctrl-C / SIGTERM."""
    how = "SIGTERM" if isinstance(exc, Terminated) else "Ctrl-C"
    note = getattr(exc, NOTE, None) or {}
    what = note.get("what", "freecloth")
    kept = note.get("kept", "the cache holds only whole artifacts (an unfinished one leaves nothing)")
    nxt = note.get("next", "run the same command again")
    return f"interrupted ({how}): {what}; kept: {kept}; next: {nxt}"


def validation_msg(err: dict) -> str:  # type: ignore[type-arg]
    """The message for one pydantic error (`ValidationError.errors()` item): 'unknown key' for an extra field, 'not
    a number (NaN)' for NaN (pydantic's own text would be a bound it fails, e.g. 'should be ≤ 2'), else pydantic's."""
    import math

    if err.get("type") == "extra_forbidden":
        return "unknown key"
    v = err.get("input")
    text_nan = isinstance(v, str) and v.strip().lower() in ("nan", "+nan", "-nan")
    if (isinstance(v, float) and math.isnan(v)) or text_nan:
        return "not a number (NaN)"
    return str(err.get("msg", "invalid")).removeprefix("Value error, ")


def one_line(text: str) -> str:
    """Control characters (a YAML key may hold a newline) escaped, so that an error stays one line."""
    import re

    return re.sub(r"[\x00-\x1f\x7f]", lambda m: repr(m.group())[1:-1], text)
