"""The staged DAG engine: content-addressed artifacts, atomic writes, per-key locks. It imports no stage."""

from pipeline.engine.cache import Artifact, Cache, Pipeline, PlannedStage, Stage, StageContext, StageResult, verify

__all__ = ["Artifact", "Cache", "Pipeline", "PlannedStage", "Stage", "StageContext", "StageResult", "verify"]
