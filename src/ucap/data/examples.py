"""Example trajectories: each agent shows every one of its moves and turns once.

For example-trajectory conditioning (paper section 2, and the
authors' code) each agent gets trajectories from real layouts in which it executes each
of its legal movement and turn actions exactly once, in its own action
order, and each of them has its full effect (no move is blocked). That makes
``1 + #moves-and-turns`` frames: 4, 3, 3, 6, 5, 10, 4, 7 for agents 0-7.

Layouts come from the *train* split of a dedicated seed stream, so examples
never show a test layout; any grid size works (the reference hard-codes 8x8
bounds). Examples are stored in the ordinary episode format.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ucap.core.embodiments import PRIMITIVES, get_embodiment, move_offset
from ucap.core.errors import UcapError
from ucap.core.locks import output_lock
from ucap.data.store import DatasetWriter, check_replaceable
from ucap.world.envs import get_level, make_env
from ucap.world.seeds import candidate_seed, layout_hash, split_of

MAX_CANDIDATES = 100_000


def _demonstrate(env, actions) -> tuple[list, list, list] | None:
    """Run ``actions``; the frames, directions and rewards if every action had its full effect."""
    obs = env.gen_obs()
    frames, directions, rewards = [obs["image"]], [obs["direction"]], []
    for a in actions:
        dx, dy, new_dir = move_offset(PRIMITIVES[a], env.agent_dir)
        expected = (env.agent_pos[0] + dx, env.agent_pos[1] + dy, new_dir)
        obs, reward, terminated, truncated, _ = env.step(a)
        if (env.agent_pos[0], env.agent_pos[1], env.agent_dir) != expected or truncated:
            return None
        frames.append(obs["image"])
        directions.append(obs["direction"])
        rewards.append(reward)
    return frames, directions, rewards


def example_episodes(level, agent, count: int, seed: int = 0) -> list[dict]:
    """``count`` example trajectories for ``agent`` on distinct train layouts of ``level``."""
    spec, emb = get_level(level), get_embodiment(agent)
    actions = emb.navigation_actions
    if not actions:
        raise UcapError(f"agent {emb.name!r} has no moves or turns to demonstrate")
    env = make_env(spec, emb)
    episodes, index = [], 0
    stream = f"{spec.name}/examples/{emb.name}"
    while len(episodes) < count:
        if index >= MAX_CANDIDATES:
            raise UcapError(f"no feasible example layout for {emb.name} on {spec.name} "
                            f"in {MAX_CANDIDATES} candidates")
        layout_seed = candidate_seed(seed, stream, 0, index)
        index += 1
        obs, _ = env.reset(seed=layout_seed)
        h = layout_hash(env.full_grid(), obs["mission"])
        if split_of(h) != "train":
            continue
        shown = _demonstrate(env, actions)
        if shown is not None:
            frames, directions, rewards = shown
            episodes.append({"frames": np.stack(frames), "directions": np.array(directions, dtype=np.uint8),
                             "actions": np.array(actions, dtype=np.uint8),
                             "rewards": np.array(rewards, dtype=np.float32), "agent": emb.id,
                             "mission": obs["mission"], "seed": layout_seed, "start_hash": h})
    return episodes


def write_episodes(episodes: list[dict], out: str | Path, level: str, attrs: dict) -> Path:
    """Store in-memory episodes in the ordinary dataset format."""
    grid = episodes[0]["frames"].shape[1:3]
    missions = sorted({e["mission"] for e in episodes})
    lengths = np.array([len(e["actions"]) for e in episodes], dtype=np.int32)
    num_frames = int(lengths.sum()) + len(episodes)
    counts: dict[str, int] = {}
    for e in episodes:
        counts[str(e["agent"])] = counts.get(str(e["agent"]), 0) + 1
    writer = DatasetWriter(out, num_episodes=len(episodes), num_frames=num_frames, grid=grid, attrs={
        **attrs, "level": level, "grid": list(grid), "num_episodes": len(episodes), "num_frames": num_frames,
        "missions": missions, "levels": [level], "agent_counts": counts}, agents=[e["agent"] for e in episodes])
    try:
        for name in ("frames", "directions", "actions", "rewards"):
            writer.append(name, np.concatenate([e[name] for e in episodes]))
        writer.append("episode_frame_start", np.concatenate([[0], np.cumsum(lengths + 1)[:-1]]))
        writer.append("episode_length", lengths)
        writer.append("episode_agent", [e["agent"] for e in episodes])
        writer.append("episode_mission", [missions.index(e["mission"]) for e in episodes])
        writer.append("episode_level", np.zeros(len(episodes)))
        writer.append("episode_seed", [e["seed"] for e in episodes])
        writer.append("episode_start_hash", [e["start_hash"] for e in episodes])
        return writer.close()
    except BaseException:
        writer.abort()
        raise


#: Examples per agent: a handful conditions a planner; more is a dataset (``ucap data generate``).
MAX_PER_AGENT = 1000


def generate_examples(level, agents, out: str | Path, per_agent: int = 1, seed: int = 0,
                      command: str = "") -> Path:
    """Write ``per_agent`` example trajectories of every agent in ``agents`` to ``out``."""
    spec = get_level(level)
    if not 1 <= per_agent <= MAX_PER_AGENT:
        raise UcapError(f"--per-agent must be 1 to {MAX_PER_AGENT}, got {per_agent}")
    check_replaceable(Path(out))  # before the work
    with output_lock(out):
        episodes = [e for agent in agents for e in example_episodes(spec, agent, per_agent, seed)]
        return write_episodes(episodes, out, spec.name, {
            "split": "examples", "command": command,
            "config": {"level": spec.name, "agents": [get_embodiment(a).name for a in agents],
                       "per_agent": per_agent, "seed": seed}})


def pad_front(frames: np.ndarray, length: int = 10) -> np.ndarray:
    """Front-pad an example's frames with empty (all-zero) frames to ``length`` frames."""
    if len(frames) > length:
        raise UcapError(f"an example of {len(frames)} frames does not fit in {length}")
    pad = np.zeros((length - len(frames), *frames.shape[1:]), dtype=frames.dtype)
    return np.concatenate([pad, frames])
