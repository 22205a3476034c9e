"""Pictures of grids, real or imagined, with minigrid's own tile renderer.

A planned frame need not be a valid grid (two agents, unknown codes...), so
cells are decoded one by one: a code minigrid cannot decode is drawn as a
magenta tile, so a person sees exactly where a plan went wrong.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from minigrid.core.grid import Grid
from minigrid.core.world_object import WorldObj

from ucap.core.grid import AGENT, EMPTY, UNSEEN

INVALID_COLOR = np.array([255, 0, 255], dtype=np.uint8)


def _decode(code) -> tuple[object, bool]:
    """(world object or None, valid) for one cell code."""
    kind, color, state = (int(v) for v in code)
    if kind in (EMPTY, UNSEEN):
        return None, kind == EMPTY and color == 0 and state == 0
    try:
        return WorldObj.decode(kind, color, state), True
    except Exception:  # unknown object/colour/state code
        return None, False


def render_grid(frame: np.ndarray, tile_size: int = 16) -> np.ndarray:
    """``(X, Y, 3)`` symbolic grid -> ``(Y * tile, X * tile, 3)`` RGB image."""
    width, height = frame.shape[:2]
    image = np.zeros((height * tile_size, width * tile_size, 3), dtype=np.uint8)
    for x in range(width):
        for y in range(height):
            code = frame[x, y]
            if int(code[0]) == AGENT:
                direction = int(code[2])
                tile = Grid.render_tile(None, agent_dir=direction if direction < 4 else None, tile_size=tile_size)
                if direction >= 4 or int(code[1]) != 0:
                    tile = tile.copy()
                    tile[: tile_size // 4, : tile_size // 4] = INVALID_COLOR
            else:
                obj, valid = _decode(code)
                tile = Grid.render_tile(obj, tile_size=tile_size)
                if not valid:
                    tile = np.full_like(tile, INVALID_COLOR)
            image[y * tile_size:(y + 1) * tile_size, x * tile_size:(x + 1) * tile_size] = tile
    return image


def render_strip(frames: list[np.ndarray], tile_size: int = 16, gap: int = 6) -> np.ndarray:
    """Frames side by side, separated by white gaps."""
    images = [render_grid(f, tile_size) for f in frames]
    h = max(i.shape[0] for i in images)
    parts = []
    for k, im in enumerate(images):
        parts.append(im)
        if k < len(images) - 1:
            parts.append(np.full((h, gap, 3), 255, dtype=np.uint8))
    return np.concatenate(parts, axis=1)


def save_png(image: np.ndarray, path: str | Path) -> Path:
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path)
    return path


def sample_figure(planner, level, agent, seed: int, inference, tile_size: int = 16) -> tuple[np.ndarray, str]:
    """One plan from a real start state, as two strips: the start and the planned frames (top), the start
    and the expert's true next frames (bottom); and the instruction. The plan is drawn as sampled (no
    snapping), to show what the planner imagines; ``inference`` gives its sampler and NFE."""
    from ucap.world.envs import make_env
    from ucap.world.expert import expert_plan

    horizon = planner.config.horizon
    env = make_env(level, agent)
    obs, _ = env.reset(seed=seed)
    plan = planner.plan(obs["image"][None], [obs["mission"]], [agent], sampler=inference.sampler, nfe=inference.nfe,
                        seed=seed)[0]
    truth = [obs["image"]]
    for action in (expert_plan(env) or [])[:horizon]:
        truth.append(env.step(action)[0]["image"])
    truth += [truth[-1]] * (horizon + 1 - len(truth))
    top = render_strip([obs["image"], *plan], tile_size)
    bottom = render_strip(truth, tile_size)
    return np.concatenate([top, np.full((6, top.shape[1], 3), 255, np.uint8), bottom], axis=0), obs["mission"]


def caption(image: np.ndarray, text: str, height: int = 16) -> np.ndarray:
    """``image`` under a white band holding ``text`` (PIL's built-in font: no font files needed)."""
    from PIL import Image, ImageDraw

    band = Image.new("RGB", (image.shape[1], height), "white")
    ImageDraw.Draw(band).text((4, 2), text, fill="black")
    return np.concatenate([np.asarray(band), image], axis=0)


def render_episode(level, agent, seed: int, controller, budget: int | None = None, tile_size: int = 16):
    """Run one episode and draw each step: the real grid, then the plan being executed (if any), under a caption
    with the instruction and the step; the last frame's caption says how the episode ended.

    Returns (list of RGB images, success). The real grid is the simulator's (``env.full_grid()``), also for an
    agent that sees only its view: a picture for people, never an input of the agent.
    """
    from ucap.models.planner.model import HORIZON
    from ucap.world.envs import get_level, make_env

    spec = get_level(level)
    env = make_env(spec, agent)
    obs, _ = env.reset(seed=seed)
    controller.begin([env], [obs])
    images, success = [], False
    blank = np.zeros_like(env.full_grid())
    horizon = getattr(controller, "horizon", HORIZON)  # blank plans as wide as the real ones
    budget = budget or spec.eval_steps
    mission = obs["mission"]
    for step in range(budget):
        action = int(controller.act([env], [obs], np.array([True]))[0])
        plan = controller.plans_log[0][-1] if getattr(controller, "plans_log", None) and controller.plans_log[0] \
            else [blank] * horizon
        strip = render_strip([env.full_grid(), *plan], tile_size)
        images.append(caption(strip, f"{mission} | step {step} of {budget}"))
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            success = info["success"]
            break
    steps = len(images)
    outcome = f"success after {steps} steps" if success else f"failure: {steps} of {budget} steps, target not reached"
    images.append(caption(render_strip([env.full_grid(), *[blank] * horizon], tile_size), f"{mission} | {outcome}"))
    return images, success


def save_gif(images: list[np.ndarray], path: str | Path, ms_per_frame: int = 500) -> Path:
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames = [Image.fromarray(im) for im in images]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=ms_per_frame, loop=0)
    return path
