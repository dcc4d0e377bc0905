"""Shared fixtures. The anny model data is built once per machine (in the freecloth cache, not a per-session tmp)."""

from __future__ import annotations

import pytest

from pipeline.body.anny import AnnyBody, default_cache_dir
from pipeline.body.points import BodyPoints, rasterize_uv


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """The tests' tensors are small: one intra-op thread is faster, and far faster on a busy 2-core machine."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def body_model() -> AnnyBody:
    """anny with the default phenotype, its model data in $FREECLOTH_CACHE (default ~/.cache/freecloth)."""
    return AnnyBody(cache_dir=default_cache_dir())


@pytest.fixture(scope="session")
def body_points(body_model: AnnyBody) -> BodyPoints:
    """The 256^2 UV body points of anny."""
    return rasterize_uv(body_model.corner_uvs, 256)


# ------------------------------------------------------------------------------------------------ pipeline fixtures
SMALL_MANIFEST = """
id: {id}
source: demo
body:
  phenotype: {{gender: 1.0, age: 0.67}}
garment:
  type: {garment}
frames:
  scan_points: 8000
  sequences:
    - {{name: rest, kind: rest, frames: 1, split: train}}
    - {{name: walk, kind: walk, frames: 5, split: train}}
    - {{name: random-t, kind: random, frames: 2, seed: 5, split: test}}
stages:
  render: {{resolution: 512}}
  shards: {{frames_per_shard: 4, leg_samples: 256}}
"""


def make_cache(root):
    """A fresh freecloth cache that shares the machine's built anny model data (never rebuilt per test)."""
    from pipeline.body.anny import default_cache_dir
    from pipeline.engine.cache import Cache

    models = default_cache_dir() / "models"
    models.mkdir(parents=True, exist_ok=True)
    root.mkdir(parents=True, exist_ok=True)
    (root / "models").symlink_to(models, target_is_directory=True)
    warp = default_cache_dir() / "warp"  # warp's compiled kernels (simulated garments): compiled once per machine
    warp.mkdir(parents=True, exist_ok=True)
    (root / "warp").symlink_to(warp, target_is_directory=True)
    return Cache(root)


def write_small_manifest(directory, subject_id="test-skirt", garment="skirt"):
    p = directory / f"{subject_id}.yaml"
    p.write_text(SMALL_MANIFEST.format(id=subject_id, garment=garment))
    return p


@pytest.fixture(scope="session")
def demo_pipeline(tmp_path_factory, body_model):
    """A small real demo subject (8 frames, 8k scan points, 512² renders) run through the whole DAG once.

    Returns {"subject", "cache", "results": {stage: StageResult}, "manifest": path}.
    """
    from pipeline.dag import PIPELINE
    from pipeline.subject import load_subject

    root = tmp_path_factory.mktemp("demo")
    manifest = write_small_manifest(root)
    subject = load_subject(manifest)
    cache = make_cache(root / "cache")
    results = PIPELINE.run(subject, cache, ["shards"], workers=2)
    return {"subject": subject, "cache": cache, "results": results, "manifest": manifest}


@pytest.fixture(scope="session")
def demo_shards(demo_pipeline):
    """Path of the small demo subject's `shards` artifact."""
    return demo_pipeline["results"]["shards"].artifact.path
