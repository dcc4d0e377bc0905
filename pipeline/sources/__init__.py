"""Data sources of the `frames` stage: `demo` (anny + procedural garments), `resynth` (user files), `synthetic`."""
