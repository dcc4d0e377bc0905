"""Parameters of the simulated garment mode (``garment.mode: simulated``; ``garment.sim`` in a manifest).

The loose garment's rest shape is the procedural garment of the same spec built on the rest-pose body at the
simulation's resolution (`columns`, `row_spacing`); it is draped under gravity at the rest pose for `drape_s`, then
every pose sequence is simulated in order from that draped state (``pipeline.sources.demo.simulate``). The
near-body top stays procedural. Units: metres, seconds, kilograms.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class SimChecks(BaseModel):
    """Per-frame quality bounds of a simulated garment (``pipeline.sources.demo.cloth_checks``); a frame outside them
    fails the `frames` stage with an error naming it. Edge crossings depend on the cloth resolution: a 2-2.5 cm grid
    pressed against a leg lets some edges chord through it with no vertex inside (measured on sim-longdress: up to
    0.8 % of the edges, 0 vertices deeper than 5 mm)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    penetration_depth: float = Field(0.005, ge=0.0, le=0.05, description="cloth deeper inside the body counts")
    max_penetrating: float = Field(0.002, ge=0.0, le=1.0, description="share of cloth vertices allowed that deep")
    max_body_crossings: float = Field(0.01, ge=0.0, le=1.0, description="share of cloth edges crossing the body")
    max_self_crossings: float = Field(0.01, ge=0.0, le=1.0, description="share of cloth edges crossing the cloth")
    max_stretch_p99: float = Field(0.2, gt=0.0, le=10.0, description="99th percentile of edge length / rest - 1")
    max_distance: float = Field(0.6, gt=0.0, le=10.0, description="explosion: cloth this far from the body")


class SimSpec(BaseModel):
    """Cloth model, time stepping and drive of the simulated garment (defaults measured on this CPU: see
    benchmarks/sim_garment.py)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    columns: int = Field(96, ge=8, le=512, description="cloth grid columns around the body")
    row_spacing: float = Field(0.02, ge=0.005, le=0.1, description="cloth grid row spacing (m)")
    fps: float = Field(30.0, ge=5.0, le=240.0, description="frame rate of the drive")
    substeps: int = Field(20, ge=1, le=200, description="solver steps per drive frame")
    iterations: int = Field(2, ge=1, le=50, description="VBD iterations per step")
    density: float = Field(0.2, gt=0.0, le=5.0, description="kg / m^2")
    stretch_stiffness: float = Field(1.0e3, gt=0.0, description="tri_ke = tri_ka")
    stretch_damping: float = Field(2.0e-4, ge=0.0)
    bend_stiffness: float = Field(1.0e-3, ge=0.0)
    bend_damping: float = Field(1.0e-2, ge=0.0)
    particle_radius: float = Field(0.004, gt=0.0, le=0.05)
    contact_stiffness: float = Field(1.0e4, gt=0.0)
    contact_damping: float = Field(1.0e-2, ge=0.0)
    friction: float = Field(0.3, ge=0.0, le=2.0)
    contact_gap: float = Field(0.01, ge=0.0, le=0.1, description="body-contact detection distance (m)")
    self_contact: bool = Field(True, description="cloth-cloth contact (VBD self-contact, ~2x the cost)")
    self_contact_margin: float = Field(0.003, gt=0.0, le=0.05, description="cloth-cloth interaction distance (m)")
    self_contact_gap: float = Field(0.003, ge=0.0, le=0.05, description="extra self-contact detection reach (m)")
    drape_s: float = Field(1.5, ge=0.0, le=20.0, description="settle at the rest pose from the rest shape")
    blend_s: float = Field(0.5, ge=0.0, le=10.0, description="rest pose -> a sequence's first pose")
    walk_period_s: float = Field(1.2, gt=0.1, le=10.0, description="duration of one gait cycle")
    walk_warmup_cycles: int = Field(1, ge=0, le=10, description="unrecorded gait cycles before the recorded one")
    move_s: float = Field(0.4, gt=0.0, le=10.0, description="random sequences: time to the next pose")
    hold_s: float = Field(0.2, ge=0.0, le=10.0, description="random sequences: time at a pose before it is kept")
    checks: SimChecks = SimChecks()
