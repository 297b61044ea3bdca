"""The toolkit's vocabulary, defined once: every other module imports these names.

Scene model (DESIGN §6), scene types and the paper's tables (DESIGN §3), the text conditions of
the narration (DESIGN §7) and the Leaderboard penalties (DESIGN §8). Plain Python (no numpy), so
the scene validator and the narration can import it as cheaply as the simulator.

Integer codes: the simulator stores commands, actor kinds and light states as indices into the
tuples below (``SceneBatch.command``, ``.kind``, ``.light``); the scene JSON holds the names.

    >>> COMMANDS[LEFT_CMD], ACTOR_KINDS[STATIC], SCENE_TYPES.index("red_light")
    ('left', 'static', 6)
"""

from __future__ import annotations

# --------------------------------------------------------------------------- #
# scene model (DESIGN §6)

#: ``"schema"`` of a scene JSON; a loader rejects any other version.
SCHEMA_VERSION = 1

#: Route commands; the index is the simulator's command code.
COMMANDS = ("follow", "straight", "left", "right", "change_left", "change_right")
FOLLOW, STRAIGHT_CMD, LEFT_CMD, RIGHT_CMD, CHANGE_LEFT_CMD, CHANGE_RIGHT_CMD = range(len(COMMANDS))

#: Actor kinds; the index is the simulator's kind code, ``NONE`` marks an empty actor slot.
ACTOR_KINDS = ("vehicle", "pedestrian", "bicycle", "static")
VEHICLE, PEDESTRIAN, BICYCLE, STATIC = range(len(ACTOR_KINDS))
NONE = -1

#: [m] footprint (length along its heading, width) of each actor kind in the built-in world.
ACTOR_SIZE: dict[str, tuple[float, float]] = {
    "vehicle": (4.6, 1.9), "pedestrian": (0.6, 0.6), "bicycle": (1.8, 0.7), "static": (4.2, 1.8)}

#: Traffic-light states of the ego's approach; the index is the simulator's light code.
LIGHT_STATES = ("none", "green", "yellow", "red")
NO_LIGHT, GREEN, YELLOW, RED = range(len(LIGHT_STATES))

#: Perception box of a scene, ego frame (clear day; fog and night shorten the forward range).
PERCEPTION_FORWARD_M = 50.0  # [m] forward range (x)
PERCEPTION_LATERAL_M = 15.0  # [m] lateral range (|y|)
PERCEPTION_REAR_M = 15.0  # [m] rear range (-x): surround sensors, same as lateral

# --------------------------------------------------------------------------- #
# scene types and the paper's tables (DESIGN §3)

SCENE_TYPES = ("turn", "normal", "braking", "speed_adjust", "junction", "pedestrian", "red_light")

#: Paper scene-type shares.
PAPER_SCENE_MIX: dict[str, float] = {"turn": 0.402, "normal": 0.278, "braking": 0.147, "speed_adjust": 0.060,
                                     "junction": 0.056, "pedestrian": 0.031, "red_light": 0.027}
#: Paper number of rejected candidates K per scene type.
PAPER_REJECTED_K: dict[str, int] = {"turn": 3, "normal": 2, "braking": 3, "speed_adjust": 2, "junction": 2,
                                    "pedestrian": 3, "red_light": 3}
#: Paper β per scene type. The published dataset card lists 0.40 for turns; the paper text 0.35.
PAPER_BETA: dict[str, float] = {"turn": 0.35, "normal": 0.12, "braking": 0.25, "speed_adjust": 0.20,
                                "junction": 0.18, "pedestrian": 0.35, "red_light": 0.35}

# --------------------------------------------------------------------------- #
# text conditions (DESIGN §7)

#: What the narration renders a scene as.
TEXT_CONDITIONS = ("template", "flat", "csn")
#: A closed-loop policy's prompt condition: a text condition, or csn under perception noise.
CSN_NOISE = "csn+noise"
PROMPT_CONDITIONS = (*TEXT_CONDITIONS, CSN_NOISE)
#: An evaluation condition without scene text: every row gets the same fixed prompt, so all that is
#: scene-specific (the command too: the raster's route channel) comes from a vision policy's visual prefix
#: (``pldpo.training.vision``).
VISION_ONLY = "vision_only"

# --------------------------------------------------------------------------- #
# closed-loop scoring (Leaderboard 1.0, DESIGN §8)

#: Multiplicative infraction score (IS) penalty per infraction.
LEADERBOARD_PENALTIES: dict[str, float] = {
    "collision_pedestrian": 0.50,
    "collision_vehicle": 0.60,
    "collision_static": 0.65,
    "red_light": 0.70,
    "stop_sign": 0.80,
}
#: Collision with an actor kind -> its infraction (bicycles are vehicles in the Leaderboard).
COLLISION_INFRACTION: dict[str, str] = {
    "pedestrian": "collision_pedestrian",
    "vehicle": "collision_vehicle",
    "bicycle": "collision_vehicle",
    "static": "collision_static",
}
