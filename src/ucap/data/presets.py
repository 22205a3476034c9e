"""Dataset presets: the paper's sizes, and smaller ones sized for 2 CPU cores.

Each preset gives, per level, the train episodes per agent (``small``), the
size of the single-agent ``large`` datasets (the size of the pooled set, as
in the paper), validation episodes per agent, and example trajectories per
agent. ``build_preset`` makes, under ``OUT/<level>/``::

    <agent>-train.zarr  <agent>-val.zarr  <agent>-large.zarr   for every agent (the paper's 8 by default)
    pooled-train.zarr   pooled-val.zarr   mixes of the training agents, 0-5 by default (no frames copied)
    examples.zarr                          example trajectories of every agent
    procedural-train.zarr                  where the preset has ``procedural`` embodiments: a mix of the
                                           training agents and random embodiments (:mod:`ucap.world.procedural`,
                                           never a held-out agent's action set), with as many episodes in
                                           all as pooled-train, each agent's in ``procedural/<agent>.zarr``
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ucap.core.embodiments import IN_DISTRIBUTION, OUT_OF_DISTRIBUTION, PAPER_AGENTS, get_embodiment
from ucap.core.errors import UcapError
from ucap.core.locks import check_output
from ucap.data.examples import generate_examples
from ucap.data.generate import GenerationConfig, generate
from ucap.data.store import open_dataset, write_mix
from ucap.world.envs import get_level


@dataclass(frozen=True)
class LevelSizes:
    small: int
    large: int
    val: int
    examples: int = 16
    procedural: int = 0  # agents in procedural-train.zarr: the training agents plus random embodiments

    def procedural_episodes(self, train_agents: int) -> int:
        """Episodes per agent of procedural-train: as many in all as the pooled training set."""
        return self.small * train_agents // self.procedural


PRESETS: dict[str, dict[str, LevelSizes]] = {
    # The paper's sizes: per agent / pooled (agents 0-5) = large.
    "paper": {"goto": LevelSizes(1_494, 8_964, 500), "goto-distractor": LevelSizes(90_000, 540_000, 5_000,
                                                                                     procedural=120),
              "goto-distractor-large": LevelSizes(25_000, 150_000, 2_500)},
    # About 1/18 of the paper on goto-distractor (the prototype's 5,000 episodes per agent).
    "quick": {"goto": LevelSizes(1_494, 8_964, 300), "goto-distractor": LevelSizes(5_000, 30_000, 500, procedural=60),
              "goto-distractor-large": LevelSizes(1_000, 6_000, 200)},
    # Minutes end to end, for the demo pipeline and smoke tests (on goto-distractor the large sets are 3x the
    # small ones, not the pooled set's size: a smoke test of the upper-bound row in a fraction of the time).
    "demo": {"goto": LevelSizes(300, 1_800, 100, 4), "goto-distractor": LevelSizes(500, 1_500, 100, 4, 30),
             "goto-distractor-large": LevelSizes(200, 1_200, 100, 4)},
    # Seconds: the end-to-end pipeline tests.
    "smoke": {"goto": LevelSizes(40, 80, 20, 2), "goto-distractor": LevelSizes(40, 80, 20, 2, 8),
             "goto-distractor-large": LevelSizes(20, 40, 10, 2)},
}


def dataset_path(root: str | Path, level: str, stem: str) -> Path:
    """Where :func:`build_preset` puts dataset ``stem`` (``standard-train``, ``pooled-val``, ``examples``...)."""
    return Path(root) / get_level(level).name / f"{stem}.zarr"


def preset_sizes(preset: str, level: str) -> LevelSizes:
    if preset not in PRESETS:
        raise UcapError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    return PRESETS[preset][get_level(level).name]


def preset_jobs(preset: str, level: str, agents=PAPER_AGENTS, **settings) -> dict[str, GenerationConfig]:
    """Every dataset of a preset for ``agents``, by file stem; ``settings`` are :class:`GenerationConfig`
    fields (``seed``, ``min_length``) shared by all of them."""
    level = get_level(level).name
    sizes = preset_sizes(preset, level)
    jobs = {}
    for agent in agents:
        name = get_embodiment(agent).name
        for stem, n, split in ((f"{name}-train", sizes.small, "train"), (f"{name}-val", sizes.val, "val"),
                               (f"{name}-large", sizes.large, "train")):
            jobs[stem] = GenerationConfig(level, name, n, split=split, **settings)
    return jobs


def procedural_jobs(preset: str, level: str, train_agents, heldout_agents, **settings) -> dict[str, GenerationConfig]:
    """The datasets of procedural-train by file stem (none where the preset has no procedural agents): the
    training agents' first episodes (a prefix of their ``-train`` sets) and those of random embodiments."""
    from ucap.world.procedural import draw_embodiments

    level = get_level(level).name
    sizes = preset_sizes(preset, level)
    if not sizes.procedural:
        return {}
    train = [get_embodiment(a) for a in train_agents]
    if sizes.procedural <= len(train):
        raise UcapError(f"the {preset} preset's {sizes.procedural} procedural agents leave no room for random "
                        f"ones beside the {len(train)} training agents")
    drawn = draw_embodiments(level, sizes.procedural - len(train), seed=settings.get("seed", 0),
                             exclude=[*train, *heldout_agents])
    n = sizes.procedural_episodes(len(train))
    return {f"procedural/{e.name}": GenerationConfig(level, e.name, n, split="train", **settings)
            for e in (*train, *drawn)}


def build_preset(preset: str, level: str, out: str | Path, workers: int | None = None, command: str = "",
                 on_start: Callable[[str, int], None] | None = None,
                 progress: Callable[[int], None] | None = None, train_agents=IN_DISTRIBUTION,
                 heldout_agents=OUT_OF_DISTRIBUTION, **settings) -> dict[str, Path]:
    """Generate (or finish) every dataset of a preset for one level and the agents, then the mixes of the
    training agents and the examples (``settings``: see :func:`preset_jobs`)."""
    level = get_level(level).name
    root = check_output(Path(out) / level, directory=True)
    root.mkdir(parents=True, exist_ok=True)
    paths = {}
    agents = [*train_agents, *heldout_agents]
    jobs = preset_jobs(preset, level, agents, **settings)
    jobs.update(procedural_jobs(preset, level, train_agents, heldout_agents, **settings))
    for stem, config in jobs.items():
        if on_start is not None:
            on_start(stem, config.total_generated)
        path = dataset_path(out, level, stem)
        path.parent.mkdir(exist_ok=True)  # procedural/
        paths[stem] = generate(config, path, workers=workers, command=command, progress=progress)
    for split in ("train", "val"):
        sources = [paths[f"{get_embodiment(a).name}-{split}"] for a in train_agents]
        target = dataset_path(out, level, f"pooled-{split}")
        if not _mix_is_current(target, sources):
            write_mix(sources, target, command=command)
        paths[f"pooled-{split}"] = target
    procedural = [paths[stem] for stem in jobs if stem.startswith("procedural/")]
    if procedural:
        target = dataset_path(out, level, "procedural-train")
        if not _mix_is_current(target, procedural):
            write_mix(procedural, target, command=command)
        paths["procedural-train"] = target
    examples = dataset_path(out, level, "examples")
    sizes, seed = preset_sizes(preset, level), next(iter(jobs.values())).seed
    if examples.exists():
        made_with = open_dataset(examples).attrs.get("config", {})
        wanted = {"per_agent": sizes.examples, "seed": seed, "agents": [get_embodiment(a).name for a in agents]}
        if any(made_with.get(key) != value for key, value in wanted.items()):
            raise UcapError(f"{examples} was made with other settings; remove it or choose another --out")
    else:
        generate_examples(level, agents, examples, per_agent=sizes.examples, seed=seed, command=command)
    paths["examples"] = examples
    return paths


def build_subset(root: str | Path, level: str, first: dict[str, str | Path], out: str | Path) -> dict[str, Path]:
    """The datasets of :func:`build_preset`'s ``root`` as seen by models trained on less data: each agent of
    ``first`` trains on that dataset alone (its ``<agent>-train``; ``pooled-train`` pools them, in that
    order), while every validation set and the examples stay ``root``'s. Every dataset is a mix: no frame is
    copied. The training agents' ``-large``, the held-out agents' ``-train`` and ``procedural-train`` are
    left out, so a model asking for them fails rather than train on the full data."""
    level = get_level(level).name
    source = Path(root) / level
    views = {f"{agent}-train": [first[agent]] for agent in first}
    views["pooled-train"] = list(first.values())
    views |= {p.stem: [p] for p in sorted(source.glob("*-val.zarr"))}
    views["examples"] = [source / "examples.zarr"]
    paths = {}
    for stem, sources in views.items():
        target = dataset_path(out, level, stem)
        target.parent.mkdir(parents=True, exist_ok=True)
        if not _mix_is_current(target, [Path(s) for s in sources]):
            write_mix(sources, target)
        paths[stem] = target
    return paths


def _mix_is_current(target: Path, sources: list[Path]) -> bool:
    try:
        mix = open_dataset(target)
    except UcapError:
        return False
    return [s.path.resolve() for s in mix.sources] == [p.resolve() for p in sources]
