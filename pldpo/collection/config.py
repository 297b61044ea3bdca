"""Settings of ``pldpo collect`` beyond the generation config (YAML key ``collect.*`` on the command line)."""

from __future__ import annotations

from dataclasses import dataclass, field

from data_gen.generation.on_policy import CHOSEN_RULES, sampling_problems
from data_gen.schema.vocab import TEXT_CONDITIONS
from data_gen.sim.route_drive import WEATHER_PRESETS

__all__ = ["CollectConfig", "SCENE_MIX_RULES"]

SCENE_MIX_RULES = ("route", "data")


@dataclass
class CollectConfig:
    """How the policy drives and what it contributes at each branch point (``pldpo collect collect.KEY=VALUE``)."""

    # policy samples per branch point (temperature sampling)
    policy_samples: int = 4
    # sampling temperature of the policy samples (> 0)
    temperature: float = 1.0
    # nucleus (top-p) of the policy samples, in (0, 1]
    top_p: float = 1.0
    # the chosen action: expert (the expert's action from the same state) | lowest_risk (any candidate)
    chosen: str = "expert"
    # [s] mean drive time between two branch points of a run while its scene is normal (open road, nothing to
    # react to): at each 0.5 s policy query the state is a branch point with probability 0.5 s / this
    branch_every_s: float = 2.0
    # [s] the same while its scene is any other type (turn, junction, pedestrian, red_light, braking,
    # speed_adjust): where the expert's data has most of its rows and the policy most of its closed-loop failures
    hazard_every_s: float = 2.0
    # route: every state the rates above pick is a branch point, so the rows follow the scene types the routes
    # pass (mostly normal road); data: a picked state of scene type t is taken only while the batch's branch
    # points of type t are below the data config's scene_mix share of them all, so the rows follow the generated
    # data's mix over the types the drives meet (the types they never meet are left out and the rest renormalised)
    scene_mix: str = "route"
    # scene_mix=data: the least share of the picked states a batch takes, so that a scene type met too rarely to
    # let the others in cannot stall it (a state over its quota is taken while the batch is below this share)
    min_take_share: float = 0.05
    # [m] length of each route the policy drives (a route that ends early is replaced by another)
    route_length_m: float = 300.0
    # routes driven side by side (one world)
    runs: int = 16
    # weather presets the routes are drawn from (uniformly)
    weathers: list[str] = field(default_factory=lambda: list(WEATHER_PRESETS))
    # text condition of the prompts the policy drives from (the rows' prompts follow prompt_condition)
    drive_condition: str = "csn"
    # the collection round this data belongs to (1 = the base policy's drives)
    iteration: int = 1
    # tokens the policy may generate per action
    max_new_tokens: int = 96
    # prompts per generation batch of the policy
    batch_size: int = 64

    def check(self) -> list[str]:
        problems = [f"collect.{n} must be >= 1, got {getattr(self, n)}" for n in ("policy_samples", "runs")
                    if getattr(self, n) < 1] + sampling_problems(self, "collect.")
        if self.chosen not in CHOSEN_RULES:
            problems.append(f"collect.chosen must be one of {list(CHOSEN_RULES)}, got {self.chosen!r}")
        for name in ("branch_every_s", "hazard_every_s"):
            if not 0.5 <= getattr(self, name) <= 60.0:
                problems.append(f"collect.{name} must be in [0.5, 60] s, got {getattr(self, name)}")
        if self.scene_mix not in SCENE_MIX_RULES:
            problems.append(f"collect.scene_mix must be one of {list(SCENE_MIX_RULES)}, got {self.scene_mix!r}")
        if not 0.0 <= self.min_take_share <= 1.0:
            problems.append(f"collect.min_take_share must be in [0, 1], got {self.min_take_share}")
        if not 20.0 <= self.route_length_m <= 2000.0:
            problems.append(f"collect.route_length_m must be in [20, 2000], got {self.route_length_m}")
        unknown = [w for w in self.weathers if w not in WEATHER_PRESETS]
        if unknown or not self.weathers:
            problems.append(f"collect.weathers must list presets of {list(WEATHER_PRESETS)}, got {self.weathers}")
        if self.drive_condition not in TEXT_CONDITIONS:
            problems.append(f"collect.drive_condition must be one of {list(TEXT_CONDITIONS)}, "
                            f"got {self.drive_condition!r}")
        return problems
