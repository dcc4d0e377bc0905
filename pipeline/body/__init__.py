"""The body layer: body-model interface, anny, SMPL-X, UV body points, parts, SDF and the geometry helpers."""
