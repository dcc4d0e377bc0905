"""freecloth preprocessing: clothed-human captures -> clothing-cut maps -> Parquet point shards.

Packages, in the order data flows:

- ``engine``  — the DAG runner and its content-addressed artifact cache (``cache``), atomic deterministic I/O (``io``).
  Imports no stage.
- ``dag``     — the DAG declaration: which stages exist, their versions, inputs and parameter models. Light (pydantic
  only), so a fully cached run never imports torch, trimesh or anny.
- ``subject`` — the YAML subject manifests.
- ``body``    — the body layer: the body-model interface (``model``), anny, the SMPL-X reader, UV body points, parts,
  the SDF, and the one home of each geometry helper (``geometry``: normals, sampling, cameras, ray casting;
  ``reconstruct``: Poisson surfaces of point clouds).
- ``sources`` — where frames come from: ``demo`` (anny poses, procedural garments, GT scans), ``resynth`` (the user's
  ReSynth/POP files), ``synthetic`` (a tiny analytic scene for unit tests).
- ``stages``  — one module per DAG stage (``body``, ``frames``, ``render``, ``segment`` + its SAM runner ``sam``,
  ``cutmap``, ``shards``): the stage's pure functions and, at the bottom, its artifact adapter ``run_<stage>``.
- ``readers`` — the public, read-only surface the model and the commands use to read artifacts.
- ``errors``, ``userfiles`` — error types, and reading user-supplied arrays with one-line errors.
"""
