"""Configuration of ``pldpo generate`` (YAML mirror: ``configs/data/*.yaml``).

Defaults are the paper's dataset (DESIGN §3): 51,124 samples from town01 over 67 routes,
the scene-type mix, K rejected per type and β per type.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Literal

from data_gen.schema.vocab import PAPER_BETA, PAPER_REJECTED_K, PAPER_SCENE_MIX, SCENE_TYPES  # noqa: F401  (re-exported)
from data_gen.sim.towns import TOWNS


def finite(value) -> bool:
    """A real number (not a bool, None, text, NaN or infinity): what every entry of a per-scene table must be."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_table(name: str, table: dict, problems: list[str]) -> None:
    unknown = sorted(set(table) - set(SCENE_TYPES))
    missing = [t for t in SCENE_TYPES if t not in table]
    if unknown:
        problems.append(f"{name} has unknown scene types {unknown} (known: {', '.join(SCENE_TYPES)})")
    if missing:
        problems.append(f"{name} lacks scene types {missing}")


@dataclass
class SimulationConfig:
    """Rollout of every candidate."""

    # [s] how long each candidate is rolled out (20 Hz physics)
    horizon_s: float = 4.0
    # [s] longer rollouts for scene types whose consequence lies further ahead (the stop line of a
    # red light, a crossing pedestrian); types not listed use horizon_s
    horizon_by_scene: dict[str, float] = field(default_factory=lambda: {"red_light": 8.0})

    def horizon_of(self, scene_type: str) -> float:
        """[s] rollout horizon of a scene type."""
        return float(self.horizon_by_scene.get(scene_type, self.horizon_s))

    def check(self) -> list[str]:
        problems = [] if 1.0 <= self.horizon_s <= 20.0 else [f"horizon_s must be in [1, 20] s, got {self.horizon_s}"]
        unknown = sorted(set(self.horizon_by_scene) - set(SCENE_TYPES))
        if unknown:
            problems.append(f"horizon_by_scene has unknown scene types {unknown} (known: {', '.join(SCENE_TYPES)})")
        for t, h in self.horizon_by_scene.items():
            if not (finite(h) and 1.0 <= h <= 20.0):
                problems.append(f"horizon_by_scene.{t} must be in [1, 20] s, got {h}")
        return problems


@dataclass
class CandidateConfig:
    """How rejected candidates are drawn."""

    # perturbations drawn per scene and round (all rolled out together)
    draws_per_round: int = 7
    # rounds of fresh draws for scenes still short of K riskier candidates
    max_rounds: int = 3
    # a rejected action must be riskier than the chosen one by more than this (severity units)
    min_risk_margin: float = 0.05

    def check(self) -> list[str]:
        problems = []
        if self.draws_per_round < 1:
            problems.append(f"draws_per_round must be >= 1, got {self.draws_per_round}")
        if self.max_rounds < 1:
            problems.append(f"max_rounds must be >= 1, got {self.max_rounds}")
        if self.min_risk_margin < 0:
            problems.append(f"min_risk_margin must be >= 0, got {self.min_risk_margin}")
        return problems


@dataclass
class RiskWeights:
    """Severity = Σ weight × component (DESIGN §8); every ranking can be explained by these."""

    # per collision with a pedestrian (0/1)
    collision_pedestrian: float = 10.0
    # per collision with a cyclist (0/1)
    collision_bicycle: float = 9.0
    # per collision with a vehicle (0/1)
    collision_vehicle: float = 8.0
    # per collision with a static obstacle (0/1)
    collision_static: float = 6.5
    # per m/s of ego speed at the first collision
    collision_speed: float = 0.3
    # entering the junction on red (0/1)
    red_light: float = 5.0
    # entering the junction at a stop sign without having stood at its line (0/1)
    stop_sign: float = 4.0
    # per m/s of speed above the limit, averaged over the rollout
    speed_excess: float = 1.0
    # × max(0, (ttc_threshold − min TTC) / ttc_threshold)
    min_ttc: float = 3.0
    # [s] TTC below this counts as risk
    ttc_threshold: float = 3.0
    # per metre outside the drivable area
    off_road: float = 1.5
    # per metre of lateral deviation from the route beyond half a lane
    route_deviation: float = 1.0
    # per metre of route progress short of the expert's
    progress: float = 0.08
    # per m/s² of acceleration beyond comfort_accel (longitudinal and lateral)
    comfort: float = 0.2
    # [m/s^2] comfortable acceleration bound
    comfort_accel: float = 3.0

    def check(self) -> list[str]:
        return [f"{f.name} must be >= 0, got {getattr(self, f.name)}" for f in fields(self)
                if getattr(self, f.name) < 0] + (["ttc_threshold must be > 0"] if self.ttc_threshold <= 0 else [])


@dataclass
class GenerateConfig:
    """``pldpo generate``: the preference dataset."""

    # town family the scenes are drawn from (town01 … town10, see data_gen.sim.towns)
    town: str = "town01"
    # routes of the town the scenes are spread over
    num_routes: int = 67
    # samples in the dataset
    num_samples: int = 51124
    # run seed: same config + seed -> identical dataset
    seed: int = 0
    # scenes generated together (vectorised); fixes the sample -> batch -> seed mapping. The world steps every
    # batch's arrays together, so a larger batch pays numpy's per-call overhead over more rows: 1,024 costs 0.53x
    # the CPU per sample of 256 (docs/world.md, "Speed of the world"); a batch is also the unit of resume
    batch_size: int = 1024
    # worker processes (batches are independent)
    workers: int = 2
    # action text format: waypoints (5 × 0.5 s + target speed) or controls
    action_format: Literal["waypoints", "controls"] = "waypoints"
    # narration condition of the prompt column (template | flat | csn | mixed: one of the three per sample)
    prompt_condition: Literal["template", "flat", "csn", "mixed"] = "csn"
    # requested share of each scene type (normalised to sum 1)
    scene_mix: dict[str, float] = field(default_factory=lambda: dict(PAPER_SCENE_MIX))
    # rejected candidates per sample, per scene type
    rejected_k: dict[str, int] = field(default_factory=lambda: dict(PAPER_REJECTED_K))
    # β per scene type, stored in the beta column (informational; the trainer has its own table)
    beta_by_scene: dict[str, float] = field(default_factory=lambda: dict(PAPER_BETA))
    # redraws of a scene whose classified type differs from the requested one
    max_scene_redraws: int = 30
    # rollout settings
    sim: SimulationConfig = field(default_factory=SimulationConfig)
    # rejected-candidate drawing
    candidates: CandidateConfig = field(default_factory=CandidateConfig)
    # risk component weights
    risk: RiskWeights = field(default_factory=RiskWeights)

    def check(self) -> list[str]:
        problems: list[str] = []
        if self.town not in TOWNS:
            problems.append(f"town {self.town!r} is not a known town family (known: {', '.join(TOWNS)})")
        for name in ("num_routes", "num_samples", "batch_size", "workers", "max_scene_redraws"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.seed < 0:
            problems.append(f"seed must be >= 0, got {self.seed}")
        for name in ("scene_mix", "rejected_k", "beta_by_scene"):
            _check_table(name, getattr(self, name), problems)
        for t, share in self.scene_mix.items():
            if not (finite(share) and share >= 0):
                problems.append(f"scene_mix.{t} must be a number >= 0, got {share}")
        if all(finite(v) for v in self.scene_mix.values()) and sum(self.scene_mix.values()) <= 0:
            problems.append("scene_mix must give some scene type a share > 0")
        most = self.candidates.draws_per_round * self.candidates.max_rounds
        for t, k in self.rejected_k.items():
            if not (finite(k) and 1 <= k <= most):
                problems.append(f"rejected_k.{t} must be in [1, draws_per_round × max_rounds = {most}], got {k}")
        for t, beta in self.beta_by_scene.items():
            if not (finite(beta) and beta > 0):
                problems.append(f"beta_by_scene.{t} must be > 0, got {beta}")
        return problems

    def shares(self) -> list[float]:
        """Scene-type shares in SCENE_TYPES order, normalised."""
        total = sum(self.scene_mix.values())
        return [self.scene_mix[t] / total for t in SCENE_TYPES]
