"""Semantics of the 19 primitive actions on hand-built grids (REFERENCE.md sections 1-3).

Expected outcomes are written here from the reference definitions; nothing is
computed with the library's own offset table (``ucap.core.embodiments.move_offset``).
Coordinates are (x, y) = (column, row); directions 0 east, 1 south, 2 west, 3 north.
"""

from __future__ import annotations

import numpy as np
import pytest
from minigrid.core.world_object import Ball, Key
from minigrid.wrappers import FullyObsWrapper

from ucap.core.embodiments import Embodiment, get_embodiment
from ucap.world.envs.layout import LayoutEnv

# --- reference definitions (REFERENCE.md) ------------------------------------

DIR = ((1, 0), (0, 1), (-1, 0), (0, -1))  # east, south, west, north
AGENT_CHAR = {0: ">", 1: "v", 2: "<", 3: "^"}
NUM_ACTIONS = 19

NAMES = {
    0: "left", 1: "right", 2: "forward", 3: "pickup", 4: "drop", 5: "toggle", 6: "done",
    7: "diagonal_left", 8: "diagonal_right", 9: "right_move", 10: "down_move",
    11: "left_move", 12: "up_move", 13: "turn_around", 14: "diagonal_backwards_left",
    15: "diagonal_backwards_right", 16: "left_move_no_turn", 17: "right_move_no_turn",
    18: "backward",
}

#: REFERENCE.md section 3, in the reference order.
AGENT_ACTIONS = {
    0: (0, 1, 2, 3, 4, 5, 6),
    1: (1, 2, 3, 4, 5, 6),
    2: (0, 2, 3, 4, 5, 6),
    3: (0, 1, 2, 3, 4, 5, 6, 7, 8),
    4: (9, 10, 11, 12, 3, 4, 5, 6),
    5: (17, 18, 16, 2, 14, 15, 8, 7, 1, 3, 4, 5, 6),
    6: (16, 17, 1, 3, 4, 5, 6),
    7: (1, 17, 14, 15, 8, 7, 3, 4, 5, 6),
    8: tuple(range(19)),
}

WSAD = {9: 0, 10: 1, 11: 2, 12: 3}  # action -> absolute direction faced
MOVES = (2, 7, 8, 9, 10, 11, 12, 14, 15, 16, 17, 18)  # every action that may change position
DIAGONALS = (7, 8, 14, 15)
NON_MOVING = (0, 1, 3, 4, 5, 6, 13)

# object ids / state in the image
EMPTY, WALL, DOOR, KEY, BALL, BOX, AGENT = 1, 2, 4, 5, 6, 7, 10
RED, YELLOW = 0, 4
OPEN, CLOSED, LOCKED = 0, 1, 2


def add(*vs):
    return tuple(int(sum(c)) for c in zip(*vs))


def neg(v):
    return (-v[0], -v[1])


def expected(action: int, pos: tuple[int, int], d: int) -> tuple[tuple[int, int], int]:
    """(position, direction) after ``action`` on open floor, from REFERENCE.md section 2."""
    fwd, right, left = DIR[d], DIR[(d + 1) % 4], DIR[(d - 1) % 4]
    if action == 0:
        return pos, (d - 1) % 4
    if action == 1:
        return pos, (d + 1) % 4
    if action == 2:
        return add(pos, fwd), d
    if action in (3, 4, 5, 6):
        return pos, d
    if action == 7:
        return add(pos, left, fwd), d
    if action == 8:
        return add(pos, right, fwd), d
    if action in WSAD:
        e = WSAD[action]
        return add(pos, DIR[e]), e
    if action == 13:
        return pos, (d + 2) % 4
    if action == 14:
        return add(pos, left, neg(fwd)), d
    if action == 15:
        return add(pos, right, neg(fwd)), d
    if action == 16:
        return add(pos, left), d
    if action == 17:
        return add(pos, right), d
    if action == 18:
        return add(pos, neg(fwd)), d
    raise AssertionError(action)


def destination(action: int, pos, d):
    """Cell a moving action tries to enter (after any wsad facing)."""
    return expected(action, pos, d)[0]


def direction_after_blocked(action: int, d: int) -> int:
    """Direction after a blocked move: wsad faces its direction, the others keep ``d``."""
    return WSAD.get(action, d)


# --- layouts ------------------------------------------------------------------

CENTER = (3, 3)


def grid_layout(d: int, cells: dict[tuple[int, int], str] | None = None, size: int = 7,
                agent=CENTER) -> str:
    """A ``size`` x ``size`` room with a wall border, the agent at ``agent`` facing ``d``."""
    rows = []
    for y in range(size):
        row = []
        for x in range(size):
            if (x, y) == tuple(agent):
                row.append(AGENT_CHAR[d])
            elif cells and (x, y) in cells:
                row.append(cells[(x, y)])
            elif x in (0, size - 1) or y in (0, size - 1):
                row.append("W")
            else:
                row.append(".")
        rows.append("".join(row))
    return "\n".join(rows)


def ring(char: str, center=CENTER) -> dict[tuple[int, int], str]:
    """All 8 neighbours of ``center`` set to ``char``."""
    cx, cy = center
    return {(cx + dx, cy + dy): char for dx in (-1, 0, 1) for dy in (-1, 0, 1) if (dx, dy) != (0, 0)}


def make(layout: str, agent="all", **kwargs) -> LayoutEnv:
    env = LayoutEnv(layout, agent=agent, **kwargs)
    env.reset(seed=0)
    return env


def state(env):
    return tuple(int(v) for v in env.agent_pos), int(env.agent_dir)


def full_obs(env) -> np.ndarray:
    """minigrid's FullyObsWrapper encoding, built by hand."""
    image = env.grid.encode()
    x, y = env.agent_pos
    image[x, y] = (AGENT, 0, env.agent_dir)
    return image


# --- sanity of the test's own layouts ----------------------------------------


def test_layout_parsing_places_agent_and_objects():
    env = make("""
        WWWWWW
        W>ABKW
        WDOL.W
        WWWWWW""")
    assert state(env) == ((1, 1), 0)
    img = env.gen_obs()["image"]
    assert img.shape == (6, 4, 3) and img.dtype == np.uint8
    assert tuple(img[1, 1]) == (AGENT, 0, 0)
    assert tuple(img[2, 1]) == (BALL, RED, 0)
    assert tuple(img[3, 1]) == (BOX, RED, 0)
    assert tuple(img[4, 1]) == (KEY, RED, 0)
    assert tuple(img[1, 2]) == (DOOR, YELLOW, CLOSED)
    assert tuple(img[2, 2]) == (DOOR, YELLOW, OPEN)
    assert tuple(img[3, 2]) == (DOOR, YELLOW, LOCKED)
    assert tuple(img[4, 2]) == (EMPTY, 0, 0)
    assert tuple(img[0, 0]) == (WALL, 5, 0)  # walls are grey


@pytest.mark.parametrize("d", range(4))
def test_agent_char_sets_direction(d):
    env = make(grid_layout(d))
    assert state(env) == (CENTER, d)
    assert env.gen_obs()["direction"] == d


@pytest.mark.parametrize("agent_id", range(9))
def test_registry_action_sets_match_reference(agent_id):
    emb = get_embodiment(agent_id)
    assert emb.actions == AGENT_ACTIONS[agent_id]
    assert emb.action_set == frozenset(AGENT_ACTIONS[agent_id])
    vec = emb.action_vector()
    assert vec.shape == (NUM_ACTIONS,)
    assert [a for a in range(NUM_ACTIONS) if vec[a] == 1] == sorted(AGENT_ACTIONS[agent_id])


def test_expected_table_is_self_consistent():
    """Guard the test's own reference table (written from REFERENCE.md)."""
    # facing east at (3, 3): fwd +x, right +y (south), left -y (north)
    p = CENTER
    assert expected(2, p, 0) == ((4, 3), 0)
    assert expected(7, p, 0) == ((4, 2), 0)  # front-left = north-east
    assert expected(8, p, 0) == ((4, 4), 0)  # front-right = south-east
    assert expected(14, p, 0) == ((2, 2), 0)  # back-left = north-west
    assert expected(15, p, 0) == ((2, 4), 0)  # back-right = south-west
    assert expected(16, p, 0) == ((3, 2), 0)
    assert expected(17, p, 0) == ((3, 4), 0)
    assert expected(18, p, 0) == ((2, 3), 0)
    # facing north: fwd -y, right +x, left -x
    assert expected(7, p, 3) == ((2, 2), 3)
    assert expected(8, p, 3) == ((4, 2), 3)
    assert expected(0, p, 0) == (p, 3) and expected(1, p, 3) == (p, 0)
    assert expected(13, p, 1) == (p, 3)
    assert expected(12, p, 1) == ((3, 2), 3)


# --- every primitive on open floor -------------------------------------------


@pytest.mark.parametrize("d", range(4))
@pytest.mark.parametrize("action", range(NUM_ACTIONS), ids=lambda a: f"{a}-{NAMES[a]}")
def test_primitive_on_open_floor(action, d):
    env = make(grid_layout(d))
    grid_before = env.grid.encode()
    obs, reward, terminated, truncated, info = env.step(action)
    exp_pos, exp_dir = expected(action, CENTER, d)
    assert state(env) == (exp_pos, exp_dir)
    assert obs["direction"] == exp_dir
    assert tuple(obs["image"][exp_pos]) == (AGENT, 0, exp_dir)
    if exp_pos != CENTER:
        assert tuple(obs["image"][CENTER]) == (EMPTY, 0, 0)
    assert info["legal"] is True
    assert env.step_count == 1
    assert reward == 0.0 and terminated is False and truncated is False
    np.testing.assert_array_equal(env.grid.encode(), grid_before)  # nothing to pick/toggle on floor


@pytest.mark.parametrize("d", range(4))
def test_open_floor_moves_reach_all_eight_neighbours(d):
    """The 8 non-wsad moves (forward, 4 diagonals, 2 strafes, backward) cover the 8 neighbours."""
    reached = set()
    for action in (2, 7, 8, 14, 15, 16, 17, 18):
        env = make(grid_layout(d))
        env.step(action)
        assert env.agent_dir == d  # these all keep direction
        reached.add(state(env)[0])
    assert reached == set(ring(".").keys())


@pytest.mark.parametrize("d", range(4))
def test_turns_compose(d):
    env = make(grid_layout(d))
    for _ in range(4):
        env.step(1)
    assert state(env) == (CENTER, d)
    env.step(0)
    env.step(0)
    assert state(env) == (CENTER, (d + 2) % 4)
    env.step(13)
    assert state(env) == (CENTER, d)


# --- blocking ------------------------------------------------------------------


BLOCKERS = {"wall": "W", "ball": "A", "box": "B", "key": "K", "closed_door": "D", "locked_door": "L"}


@pytest.mark.parametrize("blocker", BLOCKERS, ids=str)
@pytest.mark.parametrize("d", range(4))
@pytest.mark.parametrize("action", MOVES, ids=lambda a: f"{a}-{NAMES[a]}")
def test_blocked_moves_stay(action, d, blocker):
    env = make(grid_layout(d, ring(BLOCKERS[blocker])))
    grid_before = env.grid.encode()
    _, _, _, _, info = env.step(action)
    assert info["legal"] is True
    assert state(env) == (CENTER, direction_after_blocked(action, d))
    np.testing.assert_array_equal(env.grid.encode(), grid_before)


@pytest.mark.parametrize("d", range(4))
@pytest.mark.parametrize("action", MOVES, ids=lambda a: f"{a}-{NAMES[a]}")
def test_single_blocker_only_blocks_its_own_cell(action, d):
    """Only the destination is checked: a wall there blocks, a wall elsewhere does not."""
    dest = destination(action, CENTER, d)
    env = make(grid_layout(d, {dest: "W"}))
    env.step(action)
    assert state(env) == (CENTER, direction_after_blocked(action, d))
    # every other neighbour a wall, destination free: the move happens
    others = {c: "W" for c in ring(".") if c != dest}
    env = make(grid_layout(d, others))
    env.step(action)
    assert state(env) == expected(action, CENTER, d)


@pytest.mark.parametrize("d", range(4))
@pytest.mark.parametrize("action", MOVES, ids=lambda a: f"{a}-{NAMES[a]}")
def test_open_door_can_be_entered(action, d):
    env = make(grid_layout(d, ring("O")))
    env.step(action)
    exp_pos, exp_dir = expected(action, CENTER, d)
    assert state(env) == (exp_pos, exp_dir)
    obs = env.gen_obs()
    assert tuple(obs["image"][exp_pos]) == (AGENT, 0, exp_dir)
    # the door the agent left is still there, and still open
    back = make(grid_layout(d, ring("O")))
    assert tuple(obs["image"][CENTER]) == (EMPTY, 0, 0)
    assert env.grid.get(*exp_pos).type == "door" and env.grid.get(*exp_pos).is_open
    assert back.grid.get(*exp_pos).is_open


@pytest.mark.parametrize("action", (9, 10, 11, 12), ids=lambda a: f"{a}-{NAMES[a]}")
@pytest.mark.parametrize("d", range(4))
def test_blocked_wsad_turns_but_stays(action, d):
    e = WSAD[action]
    target = add(CENTER, DIR[e])
    env = make(grid_layout(d, {target: "W"}))
    env.step(action)
    assert state(env) == (CENTER, e)
    assert env.gen_obs()["direction"] == e
    assert tuple(env.gen_obs()["image"][CENTER]) == (AGENT, 0, e)


@pytest.mark.parametrize("d", range(4))
@pytest.mark.parametrize("action", DIAGONALS, ids=lambda a: f"{a}-{NAMES[a]}")
def test_diagonal_cuts_corner_between_two_walls(action, d):
    dest = destination(action, CENTER, d)
    dx, dy = dest[0] - CENTER[0], dest[1] - CENTER[1]
    assert abs(dx) == 1 and abs(dy) == 1
    walls = {(CENTER[0] + dx, CENTER[1]): "W", (CENTER[0], CENTER[1] + dy): "W"}
    env = make(grid_layout(d, walls))
    assert env.grid.get(*dest) is None
    env.step(action)
    assert state(env) == (dest, d)


def test_corner_cutting_hand_drawn():
    env = make("""
        WWWWW
        W.W.W
        W.>WW
        W...W
        WWWWW""")
    env.step(2)  # forward into the wall: blocked
    assert state(env) == ((2, 2), 0)
    env.step(7)  # front-left = north-east (3, 1), between walls (2, 1) and (3, 2)
    assert state(env) == ((3, 1), 0)


def test_move_out_of_grid_is_blocked():
    """A layout needs no wall border; moving off the grid is blocked, not an error."""
    env = make("""
        ...
        ..>
        ...""")
    env.step(2)
    assert state(env) == ((2, 1), 0)
    env.step(8)  # south-east, off grid
    assert state(env) == ((2, 1), 0)
    env.step(16)  # north, inside
    assert state(env) == ((2, 0), 0)
    env.step(12)  # up_move off grid: turns north, stays
    assert state(env) == ((2, 0), 3)


# --- toggle ----------------------------------------------------------------------


DOOR_ROW = """
    WWWWW
    W>{}.W
    WWWWW"""


def test_toggle_opens_closed_door_then_forward_enters():
    env = make(DOOR_ROW.format("D"))
    assert tuple(env.gen_obs()["image"][2, 1]) == (DOOR, YELLOW, CLOSED)
    env.step(2)
    assert state(env) == ((1, 1), 0)  # closed door blocks
    obs, *_ = env.step(5)
    assert tuple(obs["image"][2, 1]) == (DOOR, YELLOW, OPEN)
    assert state(env) == ((1, 1), 0)  # toggle does not move
    obs, *_ = env.step(2)
    assert state(env) == ((2, 1), 0)
    assert tuple(obs["image"][2, 1]) == (AGENT, 0, 0)
    obs, *_ = env.step(2)
    assert state(env) == ((3, 1), 0)
    assert tuple(obs["image"][2, 1]) == (DOOR, YELLOW, OPEN)  # door visible again once left


def test_toggle_closes_open_door():
    env = make(DOOR_ROW.format("O"))
    assert tuple(env.gen_obs()["image"][2, 1]) == (DOOR, YELLOW, OPEN)
    obs, *_ = env.step(5)
    assert tuple(obs["image"][2, 1]) == (DOOR, YELLOW, CLOSED)
    env.step(2)
    assert state(env) == ((1, 1), 0)
    obs, *_ = env.step(5)
    assert tuple(obs["image"][2, 1]) == (DOOR, YELLOW, OPEN)
    env.step(2)
    assert state(env) == ((2, 1), 0)


def test_toggle_locked_door_without_key_stays_locked():
    env = make(DOOR_ROW.format("L"))
    for _ in range(3):
        obs, *_ = env.step(5)
        assert tuple(obs["image"][2, 1]) == (DOOR, YELLOW, LOCKED)
        env.step(2)
        assert state(env) == ((1, 1), 0)


def test_locked_door_needs_key_of_its_colour():
    env = make("""
        WWWWW
        WK.LW
        W^..W
        WWWWW""")
    env.step(3)  # pick up the red key at (1, 1)
    assert isinstance(env.carrying, Key) and env.carrying.color == "red"
    env.step(8)  # diagonal right: north-east -> (2, 1), still facing north
    env.step(1)  # face east, front is the locked yellow door (3, 1)
    assert state(env) == ((2, 1), 0)
    obs, *_ = env.step(5)
    assert tuple(obs["image"][3, 1]) == (DOOR, YELLOW, LOCKED)  # red key does not fit
    env.carrying = Key("yellow")
    obs, *_ = env.step(5)
    assert tuple(obs["image"][3, 1]) == (DOOR, YELLOW, OPEN)
    env.step(2)
    assert state(env) == ((3, 1), 0)


def test_toggle_on_wall_or_floor_changes_nothing():
    env = make(grid_layout(0, {(4, 3): "W"}))
    before = env.gen_obs()["image"]
    obs, *_ = env.step(5)
    np.testing.assert_array_equal(obs["image"], before)
    env.step(1)  # facing empty floor
    before = env.gen_obs()["image"]
    obs, *_ = env.step(5)
    np.testing.assert_array_equal(obs["image"], before)


# --- pickup / drop ------------------------------------------------------------------


@pytest.mark.parametrize("char,obj_id", [("A", BALL), ("B", BOX), ("K", KEY)])
def test_pickup_and_drop(char, obj_id):
    env = make(DOOR_ROW.format(char))
    assert env.carrying is None
    assert tuple(env.gen_obs()["image"][2, 1]) == (obj_id, RED, 0)
    obs, *_ = env.step(3)
    assert env.carrying is not None and env.carrying.color == "red"
    assert tuple(obs["image"][2, 1]) == (EMPTY, 0, 0)
    assert env.grid.get(2, 1) is None
    assert state(env) == ((1, 1), 0)
    obs, *_ = env.step(2)  # the cell is free now
    assert state(env) == ((2, 1), 0)
    obs, *_ = env.step(4)  # drop onto (3, 1)
    assert env.carrying is None
    assert tuple(obs["image"][3, 1]) == (obj_id, RED, 0)
    env.step(2)
    assert state(env) == ((2, 1), 0)  # the dropped object blocks


def test_pickup_ball_is_ball_instance():
    env = make(DOOR_ROW.format("A"))
    env.step(3)
    assert isinstance(env.carrying, Ball)


def test_pickup_needs_free_hands_and_drop_needs_free_cell():
    env = make("""
        WWWWW
        W>A.W
        W.A.W
        WWWWW""")
    env.step(3)
    carried = env.carrying
    assert carried is not None
    env.step(2)  # (2, 1), facing east
    env.step(1)  # face south: ball at (2, 2)
    before = env.gen_obs()["image"]
    obs, *_ = env.step(3)  # hands full: nothing happens
    assert env.carrying is carried
    np.testing.assert_array_equal(obs["image"], before)
    obs, *_ = env.step(4)  # front cell occupied: cannot drop
    assert env.carrying is carried
    np.testing.assert_array_equal(obs["image"], before)
    env.step(1)  # face west, (1, 1) empty
    obs, *_ = env.step(4)
    assert env.carrying is None
    assert tuple(obs["image"][1, 1]) == (BALL, RED, 0)


def test_pickup_nothing_and_drop_nothing_are_noops():
    env = make(grid_layout(0))
    before = env.gen_obs()["image"]
    for action in (3, 4):
        obs, *_ = env.step(action)
        np.testing.assert_array_equal(obs["image"], before)
        assert env.carrying is None


def test_cannot_pick_up_door_or_wall():
    env = make(DOOR_ROW.format("D"))
    env.step(3)
    assert env.carrying is None
    assert tuple(env.gen_obs()["image"][2, 1]) == (DOOR, YELLOW, CLOSED)


# --- legality ------------------------------------------------------------------------


ILLEGAL_CASES = [(agent, a) for agent in range(8) for a in range(NUM_ACTIONS) if a not in AGENT_ACTIONS[agent]]
LEGAL_CASES = [(agent, a) for agent in range(8) for a in AGENT_ACTIONS[agent]]


@pytest.mark.parametrize("agent,action", ILLEGAL_CASES, ids=[f"agent{g}-{NAMES[a]}" for g, a in ILLEGAL_CASES])
def test_illegal_action_is_counted_noop(agent, action):
    d = 1
    env = make(grid_layout(d), agent=agent)
    # on open floor every illegal action would change the state if it were legal
    assert expected(action, CENTER, d) != (CENTER, d)
    grid_before = env.grid.encode()
    obs_before = env.gen_obs()["image"]
    obs, reward, terminated, truncated, info = env.step(action)
    assert info["legal"] is False
    assert state(env) == (CENTER, d)
    assert env.step_count == 1
    np.testing.assert_array_equal(env.grid.encode(), grid_before)
    np.testing.assert_array_equal(obs["image"], obs_before)
    assert reward == 0.0 and terminated is False and truncated is False
    obs, *_ , info = env.step(action)  # and again: still counted
    assert env.step_count == 2 and info["legal"] is False and state(env) == (CENTER, d)


@pytest.mark.parametrize("agent,action", LEGAL_CASES, ids=[f"agent{g}-{NAMES[a]}" for g, a in LEGAL_CASES])
def test_legal_action_is_applied(agent, action):
    d = 1
    env = make(grid_layout(d), agent=agent)
    *_, info = env.step(action)
    assert info["legal"] is True
    assert state(env) == expected(action, CENTER, d)
    assert env.step_count == 1


@pytest.mark.parametrize("action", (3, 4, 5), ids=lambda a: NAMES[a])
def test_illegal_interaction_is_noop(action):
    """An embodiment without interactions cannot pick up, drop or toggle."""
    movers = Embodiment(id=1000, name="test_movers_only", actions=(0, 1, 2))
    front = {3: "A", 4: ".", 5: "D"}[action]
    env = make(DOOR_ROW.format(front), agent=movers)
    if action == 4:
        env.carrying = Ball("red")
    grid_before = env.grid.encode()
    carrying_before = env.carrying
    *_, info = env.step(action)
    assert info["legal"] is False
    assert env.step_count == 1
    assert env.carrying is carrying_before
    np.testing.assert_array_equal(env.grid.encode(), grid_before)
    np.testing.assert_array_equal(env.gen_obs()["image"], full_obs(env))


# --- observation ------------------------------------------------------------------------


RICH_LAYOUT = """
    WWWWWWWWW
    W.A.D.K.W
    W.B.W.L.W
    WO.>W.A.W
    W.K.D.B.W
    W.A.O...W
    WWWWWWWWW"""


@pytest.mark.parametrize("seed", range(4))
def test_observation_matches_fully_obs_wrapper(seed):
    env = make(RICH_LAYOUT, max_steps=10_000)
    wrapper = FullyObsWrapper(env)
    rng = np.random.default_rng(seed)
    # bias towards interactions so the grid keeps changing
    weights = np.ones(NUM_ACTIONS)
    weights[[3, 4, 5]] = 4.0
    weights /= weights.sum()
    changes = 0
    prev_grid = env.grid.encode()
    obs = env.gen_obs()
    np.testing.assert_array_equal(obs["image"], full_obs(env))
    for _ in range(400):
        action = int(rng.choice(NUM_ACTIONS, p=weights))
        obs, *_ = env.step(action)
        expected_image = full_obs(env)
        np.testing.assert_array_equal(obs["image"], expected_image)
        np.testing.assert_array_equal(env.gen_obs()["image"], expected_image)
        np.testing.assert_array_equal(wrapper.observation(obs)["image"], obs["image"])
        assert obs["direction"] == env.agent_dir
        assert obs["image"].dtype == np.uint8 and obs["image"].shape == (9, 7, 3)
        grid = env.grid.encode()
        changes += int(not np.array_equal(grid, prev_grid))
        prev_grid = grid
    assert changes >= 3  # the sequence really did pick up / drop / toggle things


def test_observation_image_is_a_copy():
    env = make(DOOR_ROW.format("A"))
    obs = env.gen_obs()
    obs["image"][2, 1] = (EMPTY, 0, 0)
    assert tuple(env.gen_obs()["image"][2, 1]) == (BALL, RED, 0)


def test_observation_fresh_after_reset():
    env = make(DOOR_ROW.format("D"))
    env.step(5)  # open
    env.step(2)
    assert tuple(env.gen_obs()["image"][2, 1]) == (AGENT, 0, 0)
    obs, _ = env.reset(seed=1)
    np.testing.assert_array_equal(obs["image"], full_obs(env))
    assert tuple(obs["image"][2, 1]) == (DOOR, YELLOW, CLOSED)
    assert state(env) == ((1, 1), 0) and env.step_count == 0


def test_observation_tracks_repeated_toggles():
    """The cached grid encoding is refreshed after every interaction."""
    env = make(DOOR_ROW.format("D"))
    for expected_state in (OPEN, CLOSED, OPEN, CLOSED):
        obs, *_ = env.step(5)
        assert tuple(obs["image"][2, 1]) == (DOOR, YELLOW, expected_state)
        np.testing.assert_array_equal(obs["image"], full_obs(env))


# --- step return types, truncation, reward ------------------------------------------------


@pytest.mark.parametrize("action", range(NUM_ACTIONS), ids=lambda a: f"{a}-{NAMES[a]}")
def test_step_return_types(action):
    env = make(grid_layout(0), max_steps=50)
    result = env.step(action)
    assert len(result) == 5
    obs, reward, terminated, truncated, info = result
    assert type(reward) is float
    assert type(terminated) is bool and type(truncated) is bool
    assert set(obs) >= {"image", "direction", "mission"}
    assert isinstance(info, dict) and type(info["legal"]) is bool


def test_step_accepts_numpy_integer():
    env = make(grid_layout(0))
    env.step(np.int64(2))
    assert state(env) == ((4, 3), 0)


@pytest.mark.parametrize("max_steps", (1, 3, 7))
def test_truncated_exactly_at_max_steps(max_steps):
    env = make(grid_layout(0), max_steps=max_steps)
    for t in range(1, max_steps + 1):
        _, reward, terminated, truncated, _ = env.step(6)
        assert env.step_count == t
        assert truncated is (t == max_steps)
        assert terminated is False and reward == 0.0


def test_truncation_counts_illegal_steps():
    env = make(grid_layout(0), agent=0, max_steps=3)
    flags = [env.step(18)[3] for _ in range(3)]  # backward is illegal for the standard agent
    assert flags == [False, False, True]
    assert state(env) == (CENTER, 0)


@pytest.mark.parametrize("max_steps", (10, 64))
@pytest.mark.parametrize("delay", (0, 3))
def test_reward_on_forward_success(max_steps, delay):
    env = make("""
        WWWWWW
        W>..AW
        WWWWWW""", targets=[(4, 1)], max_steps=max_steps)
    for _ in range(delay):
        _, reward, terminated, _, _ = env.step(6)
        assert reward == 0.0 and terminated is False
    _, reward, terminated, truncated, _ = env.step(2)  # now at (2, 1), facing (3, 1)
    assert reward == 0.0 and terminated is False
    _, reward, terminated, truncated, info = env.step(2)  # at (3, 1), facing the target
    k = delay + 2
    assert state(env) == ((3, 1), 0)
    assert type(reward) is float
    assert reward == pytest.approx(1 - 0.9 * k / max_steps)
    assert terminated is True and truncated is False
    assert info["success"] is True


@pytest.mark.parametrize("action", (9, 10, 11, 12), ids=lambda a: f"{a}-{NAMES[a]}")
@pytest.mark.parametrize("blocked", (False, True), ids=("moves", "blocked"))
def test_reward_on_wsad_success(action, blocked):
    """The reference returned the reward in ``truncated`` for wsad moves; ucap must not."""
    e = WSAD[action]
    start_dir = (e + 1) % 4  # not already facing the target
    max_steps = 20
    target = add(CENTER, DIR[e]) if blocked else add(CENTER, DIR[e], DIR[e])
    env = make(grid_layout(start_dir, {target: "A"}), targets=[target], max_steps=max_steps)
    env.step(6)
    env.step(6)
    _, reward, terminated, truncated, info = env.step(action)
    exp_pos = CENTER if blocked else add(CENTER, DIR[e])
    assert state(env) == (exp_pos, e)
    assert type(reward) is float and type(truncated) is bool
    assert reward == pytest.approx(1 - 0.9 * 3 / max_steps)
    assert terminated is True
    assert truncated is False
    assert info["success"] is True


@pytest.mark.parametrize("action", (0, 1, 13, 7, 8, 16, 17, 18), ids=lambda a: f"{a}-{NAMES[a]}")
def test_reward_for_any_action_ending_in_front_of_target(action):
    """Success is checked after every step: turns and sidesteps count too."""
    d = 0
    pos, new_dir = expected(action, CENTER, d)
    target = add(pos, DIR[new_dir])
    env = make(grid_layout(d, {target: "A"}), targets=[target], max_steps=10)
    _, reward, terminated, _, _ = env.step(action)
    assert state(env) == (pos, new_dir)
    assert terminated is True
    assert reward == pytest.approx(1 - 0.9 * 1 / 10)


def test_no_reward_when_not_facing_target():
    env = make(grid_layout(0, {(5, 3): "A"}), targets=[(5, 3)], max_steps=10)
    _, reward, terminated, _, info = env.step(1)  # facing south
    assert reward == 0.0 and terminated is False and info["success"] is False


def test_success_on_last_step_is_rewarded_and_truncated():
    env = make("""
        WWWWW
        W>.AW
        WWWWW""", targets=[(3, 1)], max_steps=1)
    _, reward, terminated, truncated, _ = env.step(2)
    assert reward == pytest.approx(0.1)
    assert terminated is True and truncated is True


# --- invalid action ids -----------------------------------------------------------------


@pytest.mark.parametrize("action", (19, -1, 100))
def test_out_of_range_action_raises(action):
    env = make(grid_layout(0))
    with pytest.raises(ValueError, match=r"is not a primitive action id \(0\.\.18\)"):
        env.step(action)
    assert env.step_count == 0
    assert state(env) == (CENTER, 0)
