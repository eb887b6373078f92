"""The data the training benchmarks share (run as `python benchmarks/<name>.py`, which puts
this folder on `sys.path`): a solved dataset's train split with its co-state structure, the
validation set, and random training sets drawn from the train split."""

from pathlib import Path

import numpy as np

import nash_jax
from nash_jax import learn
from nash_jax.data import trajectory_structure


class TrainingData:
    """A dataset folder (`nash-jax data` / `nash-jax reproduce`), loaded for training.

    **Arguments:**
    - `path`: the dataset folder.

    Attributes: `game` (the paper's intersection game), `dataset`, `train` (the train
    split's arrays), `structure` (its co-state structure, `(N, P, 4)`), `validation` (the
    validation split as one early-stopping set, with trajectories).
    """

    def __init__(self, path: Path):
        self.game = nash_jax.intersection()
        self.dataset = nash_jax.load_dataset(path, self.game)
        self.train = self.dataset["train"]
        self.structure = trajectory_structure(self.train, self.game)
        self.validation = learn.training_set(self.dataset["validation"], self.game, self.dataset.times, trajectories=True)

    def random_sets(self, size: int, runs: int, rng: np.random.Generator) -> list[learn.TrainingSet]:
        """`runs` training sets of `size` train trajectories each (drawn without replacement
        within a set, independently across sets), padded to `31 size` samples."""
        N = self.train["grid_index"].shape[0]
        times = self.dataset.times
        return [learn.training_set(self.train, self.game, times, indices=np.sort(rng.choice(N, size, replace=False)),
                                   structure=self.structure, capacity=len(times) * size) for _ in range(runs)]  # fmt: skip
