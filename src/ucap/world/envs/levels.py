"""The three BabyAI GoTo levels of the paper, for any embodiment.

Built on minigrid's own BabyAI classes (``RoomGridLevel`` and ``GoTo``), with
the embodiment-aware step of :mod:`ucap.world.envs.embodied`. Success and reward
are BabyAI's ``GoToInstr``: success as soon as the agent's front cell holds an
object matching the instruction, checked after every step whatever the
action; reward ``1 - 0.9 * step_count / max_steps`` on success, else 0.

The layout depends only on the seed, never on the agent, so every agent (and
every method) can be evaluated on identical episodes.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass, field

from minigrid.core.constants import COLOR_NAMES
from minigrid.envs.babyai.core.roomgrid_level import RoomGridLevel
from minigrid.envs.babyai.core.verifier import GoToInstr, ObjDesc
from minigrid.envs.babyai.goto import GoTo

from ucap.core.errors import UcapError
from ucap.core.grid import DROP
from ucap.world.envs.embodied import EmbodiedMixin

OBJECT_TYPES = ("ball", "box", "key")
#: The 18 fixed instructions of the 8x8 levels, as (colour, type).
INSTRUCTIONS = tuple((color, kind) for color in COLOR_NAMES for kind in OBJECT_TYPES)


class EmbodiedBabyAI(EmbodiedMixin):
    """BabyAI verification on top of the embodied step, and quiet resets."""

    def _task_status(self, action: int) -> tuple[float, bool]:
        # As RoomGridLevel.step: a dropped object's position must be re-tracked.
        if action == DROP:
            self.update_objs_poss()
        status = self.instrs.verify(action)
        if status == "success":
            return self._reward(), True
        if status == "failure":
            return 0.0, True
        return 0.0, False

    def _gen_grid(self, width, height):
        # RoomGridLevel prints "Sampling rejected: ..." on every rejected layout.
        with contextlib.redirect_stdout(io.StringIO()):
            super()._gen_grid(width, height)

    @property
    def target_cells(self) -> list[tuple[int, int]]:
        """Cells whose object satisfies the instruction (BabyAI tracks initial positions)."""
        return [(int(p[0]), int(p[1])) for p in self.instrs.desc.obj_poss]


class GoToObjectLevel(EmbodiedBabyAI, RoomGridLevel):
    """Go to an object in a single 8x8 room, with optional distractors.

    ## Mission space
    "go to the {color} {type}" (or "go to a ..." when a distractor shares the
    target's description), one of 18 fixed instructions: colours red, green,
    blue, purple, yellow, grey; types ball, box, key. The instruction is drawn
    uniformly from the seed unless ``instruction=(color, type)`` fixes it.

    ## Observation
    ``{"image": 8 x 8 x 3 uint8 full grid, "direction": 0..3, "mission": str}``.

    ## Action space
    ``Discrete(19)`` primitive actions; those outside the agent's embodiment are no-ops.

    ## Rewards
    ``1 - 0.9 * step_count / max_steps`` on success, 0 otherwise.

    ## Termination
    Success (facing a matching object), or truncation at ``max_steps`` (64).

    ## Registered ids
    ``ucap/GoTo-v0`` (no distractor), ``ucap/GoToDistractor-v0`` (3 distractors).
    """

    def __init__(self, agent="standard", num_dists: int = 0, room_size: int = 8,
                 instruction: tuple[str, str] | None = None, **kwargs):
        if instruction is not None and tuple(instruction) not in INSTRUCTIONS:
            raise UcapError(f"unknown instruction {instruction!r}; expected (color, type) from {INSTRUCTIONS}")
        self.num_dists = num_dists
        self.instruction = tuple(instruction) if instruction is not None else None
        super().__init__(num_rows=1, num_cols=1, room_size=room_size, **kwargs)
        self._setup_embodiment(agent)

    def gen_mission(self):
        self.place_agent()
        color, kind = self.instruction or INSTRUCTIONS[self._rand_int(0, len(INSTRUCTIONS))]
        self.add_object(0, 0, kind, color)
        self.add_distractors(num_distractors=self.num_dists, all_unique=False)
        self.check_objs_reachable()
        self.instrs = GoToInstr(ObjDesc(kind, color))


class GoToMazeLevel(EmbodiedBabyAI, GoTo):
    """Go to an object in a 3x3 maze of 7x7 rooms (19 x 19 grid), minigrid's GoToObjMazeS7 layout.

    ## Mission space
    "go to a/the {color} {type}", the target drawn among the 7 objects.

    ## Observation
    ``{"image": 19 x 19 x 3 uint8 full grid, "direction": 0..3, "mission": str}``.

    ## Action space
    ``Discrete(19)`` primitive actions; those outside the agent's embodiment are no-ops.
    The doors are closed but not locked: agents open them with ``toggle``.

    ## Rewards
    ``1 - 0.9 * step_count / max_steps`` on success, 0 otherwise.

    ## Termination
    Success, or truncation at ``max_steps`` (441 = 7^2 x 9).

    ## Registered ids
    ``ucap/GoToDistractorLarge-v0``.
    """

    def __init__(self, agent="standard", num_dists: int = 7, room_size: int = 7, **kwargs):
        super().__init__(room_size=room_size, num_rows=3, num_cols=3, num_dists=num_dists,
                         doors_open=False, **kwargs)
        self._setup_embodiment(agent)


@dataclass(frozen=True)
class LevelSpec:
    """A named level: how to build it and its default evaluation budget."""

    name: str
    gym_id: str
    entry_point: type
    kwargs: dict = field(default_factory=dict)
    #: Step budget for evaluation (the reference's effective budgets).
    eval_steps: int = 18
    description: str = ""

    def make(self, agent="standard", **overrides):
        return self.entry_point(agent=agent, **{**self.kwargs, **overrides})


LEVELS: dict[str, LevelSpec] = {
    spec.name: spec for spec in (
        LevelSpec("goto", "ucap/GoTo-v0", GoToObjectLevel, {"num_dists": 0}, 18,
                  "8x8 room, one object, 18 fixed instructions"),
        LevelSpec("goto-distractor", "ucap/GoToDistractor-v0", GoToObjectLevel, {"num_dists": 3}, 18,
                  "8x8 room, target + 3 distractors"),
        LevelSpec("goto-distractor-large", "ucap/GoToDistractorLarge-v0", GoToMazeLevel, {}, 102,
                  "19x19 maze of 3x3 rooms, 7 objects, closed doors"),
    )
}


def get_level(level: str | LevelSpec) -> LevelSpec:
    """A level by name (``goto``, ``goto-distractor``, ``goto-distractor-large``) or gym id."""
    if isinstance(level, LevelSpec):
        return level
    for spec in LEVELS.values():
        if level in (spec.name, spec.gym_id):
            return spec
    raise UcapError(f"unknown level {level!r}; known levels: {', '.join(LEVELS)}")


def parse_levels(spec: str) -> list[LevelSpec]:
    """``all`` or a comma list of level names."""
    if spec.strip() == "all":
        return list(LEVELS.values())
    return [get_level(s.strip()) for s in spec.split(",") if s.strip()]


def make_env(level: str | LevelSpec, agent="standard", **kwargs):
    """Build a level for an agent (name or id), without gymnasium's wrappers (fastest)."""
    return get_level(level).make(agent=agent, **kwargs)
