"""User-facing errors: the CLI prints their message as one line and exits 1 (no traceback)."""

from __future__ import annotations


class FreeclothError(Exception):
    """An error caused by the user's input or environment, with a message that names the file and field."""


class ManifestError(FreeclothError):
    """A subject manifest is invalid: message is '<file>: <field>: <problem>'."""


class ArtifactError(FreeclothError):
    """A cached artifact is missing, corrupt or of an old schema."""
