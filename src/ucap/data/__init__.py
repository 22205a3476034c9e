"""Expert datasets: generation, the zarr storage format, pooling, windows, example trajectories."""

from ucap.data.generate import GenerationConfig, generate, merge
from ucap.data.store import Dataset, open_dataset, write_mix

__all__ = ["Dataset", "GenerationConfig", "generate", "merge", "open_dataset", "write_mix"]
