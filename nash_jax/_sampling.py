"""Latin-hypercube samples of a game's initial-state box (SPEC.md: Data and evaluation)."""

import inspect
import numbers

import numpy as np
from scipy.stats import qmc

from ._game import AbstractGame

# scipy >= 1.15 names the generator argument `rng`; older releases call it `seed`. Both
# use a `numpy.random.Generator` as it is, so the samples do not depend on the release.
_RNG_KEYWORD = "rng" if "rng" in inspect.signature(qmc.LatinHypercube).parameters else "seed"


def _box(game_or_box) -> tuple[np.ndarray, np.ndarray]:
    """`(lo, hi)` as float arrays of one shape `(d,)`, checked."""
    if isinstance(game_or_box, AbstractGame):
        box = game_or_box.initial_state_box()
        if box is None:
            raise ValueError(
                f"latin_hypercube: {type(game_or_box).__name__} has no initial-state box "
                "(`initial_state_box()` is None); pass `(lo, hi)` instead"
            )
    else:
        box = game_or_box
    try:
        lo, hi = box
    except (TypeError, ValueError):
        raise ValueError(
            f"latin_hypercube: expected a game or a pair `(lo, hi)`, got {game_or_box!r}"
        ) from None
    lo = np.atleast_1d(np.asarray(lo, dtype=float))
    hi = np.atleast_1d(np.asarray(hi, dtype=float))
    if lo.ndim != 1 or lo.shape != hi.shape or lo.size == 0:
        raise ValueError(
            f"latin_hypercube: `lo` and `hi` must be vectors of one length, got shapes "
            f"{lo.shape} and {hi.shape}"
        )
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("latin_hypercube: the box must be finite")
    if not np.all(lo <= hi):
        raise ValueError(f"latin_hypercube: need lo <= hi in every entry, got lo={lo}, hi={hi}")
    return lo, hi


def latin_hypercube(
    game_or_box: AbstractGame | tuple[np.ndarray, np.ndarray],
    n: int,
    seed: int | None = 0,
) -> np.ndarray:
    """`n` Latin-hypercube samples of a box, e.g. the paper's initial-state domain X0.

    Each axis of the box is cut into `n` equal strata and every stratum holds exactly one
    sample (scipy's `qmc.LatinHypercube`, scrambled), so the samples cover each coordinate
    evenly.

    **Arguments:**
    - `game_or_box`: a game (its `initial_state_box()` is used; for
      `nash_jax.intersection()` that is `d_i in [15, 20]`, `v_i in [18, 25]`) or a pair
      `(lo, hi)` of vectors with `lo <= hi` (an entry with `lo == hi` is that value in
      every sample, e.g. a fixed initial speed).
    - `n`: number of samples, `>= 1`.
    - `seed`: integer seed; the same seed gives the same samples. `None` draws fresh
      entropy.

    **Returns:** a float64 array `(n, d)` inside `[lo, hi]`.

    **Raises:** `ValueError` for `n < 1`, a game without a box, or a malformed box.
    """
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
        raise ValueError(f"latin_hypercube: `n` must be an integer >= 1, got {n!r}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, numbers.Integral)):
        raise ValueError(f"latin_hypercube: `seed` must be an integer or None, got {seed!r}")
    lo, hi = _box(game_or_box)
    sampler = qmc.LatinHypercube(lo.size, **{_RNG_KEYWORD: np.random.default_rng(seed)})
    unit = sampler.random(int(n))
    return unit * (hi - lo) + lo  # qmc.scale's arithmetic, allowing lo == hi
