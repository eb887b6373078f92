"""PMP-compliance active learning (the paper's Alg. 1; SPEC.md: Active learning).

Runs `R` independent active learners at once (stacked models, one `TrainingSet` per run
padded to a common capacity). One iteration, for every run `r` still below its budget:

1. draw `candidates` states without replacement from run `r`'s remaining acquisition pool
   (seeded by `(seed, r, iteration)`);
2. score every `(x0, t0)`, `t0 in times` (`acquisition_scores` of the run's co-state
   network, all runs in one compiled call);
3. rank each drawn state by its best-scoring start time and take the best `picks` states
   (one game `(x0, t0*)` per state), plus `spare` more in rank order;
4. solve all runs' picked games in one `nash_jax.solve` call (`t0 > 0` allowed; with
   `ActiveOptions.warm_start`, each game warm-started from its own run's network); keep, in
   rank order, the first converged ones up to the run's remaining budget; a game that
   did not converge is counted in `failed` and never enters a training set;
5. remove the picked states from the run's pool (solved or not), add the kept solutions'
   samples on `times ∩ [t0, T]` to the run's training set;
6. retrain every run (`train_many`), warm-started from its current parameters (the
   normalisation fitted on the initial set is kept; Adam's moments start afresh).

Budgets count BVP solutions, trajectories of the initial set included: a run with
budget 100 started from 50 trajectories ends with 50 solutions of its own choosing.
"""

import dataclasses

import jax
import numpy as np

from .._game import AbstractGame
from .._solver._solve import SolverOptions, solve
from ..data._grid import cost_to_go
from ..data._structure import fit_costate_structure, trajectory_structure
from ._acquisition import DEFAULT_STEPS, acquisition_scores_many
from ._models import model_count
from ._samples import TrainingSet, concatenate_sets, stack_sets, training_set
from ._train import TrainOptions, train_many
from ._warm_start import stacked_model_warm_start


@dataclasses.dataclass(frozen=True)
class ActiveOptions:
    """Settings of Alg. 1 (defaults: the paper's).

    - `candidates`: states drawn from the acquisition pool per iteration (paper: 50).
    - `picks`: BVPs solved and added per iteration (paper: 10).
    - `spare`: extra ranked games solved per iteration to replace ones that fail.
    - `steps`: RK4 steps of the acquisition's roll-outs.
    - `warm_start`: start each run's solves from its own co-state network
      (`stacked_model_warm_start`; `solve` runs the cold search where that start does not
      converge within `SolverOptions.warm_start_iterations`). Off by default: a start that
      converges stands for its state without the cold search, so the kept equilibrium is
      the one followed from the network's prediction, not the lowest the cold search finds.
    """

    candidates: int = 50
    picks: int = 10
    spare: int = 2
    steps: int = DEFAULT_STEPS
    warm_start: bool = False

    def __post_init__(self):
        for name in ("candidates", "picks", "steps"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"ActiveOptions: `{name}` must be an integer >= 1, got {v!r}")
        if not isinstance(self.spare, (int, np.integer)) or self.spare < 0:
            raise ValueError(f"ActiveOptions: `spare` must be an integer >= 0, got {self.spare!r}")
        if self.picks + self.spare > self.candidates:
            raise ValueError(
                f"ActiveOptions: `picks + spare` ({self.picks + self.spare}) must be <= "
                f"`candidates` ({self.candidates})"
            )


DENSE_FIELDS = ("ts", "states", "costates", "controls")
"""Fields of `interpolated_samples` a run's kept samples drop once the structure is fitted
(the training sets need only the samples on `times` and `structure_y`)."""


def interpolated_samples(eq, game: AbstractGame, times) -> dict[str, np.ndarray]:
    """A split-like dict of solved games, sampled on `times` by linear interpolation in
    time of each trajectory's dense grid (the paper's "interpolated over T0"; a game
    started at `t0 > 0` has grid spacing `(T - t0) / (K - 1)`, on which `times` need not
    lie). Samples before a game's `t0` are NaN with `grid_index = -1`.

    **Arguments:**
    - `eq`: `Equilibria` (numpy or JAX arrays) of `N` games.
    - `game`: the game.
    - `times`: `(S,)`.

    **Returns:** dict with `x0`, `t0`, `ts`, `states`, `costates`, `controls`, `converged`,
    `values`, and `grid_states (N, S, n)`, `grid_values (N, S, P)` (cost-to-go),
    `grid_costates (N, S, P, n)`, `grid_controls (N, S, P)`, `grid_index (N, S)` (0 where
    sampled: an interpolated sample has no grid index of its own).
    """
    eq = jax.tree.map(np.asarray, eq)
    times = np.asarray(times, dtype=float)
    ts = np.asarray(eq.ts, dtype=float)
    V = cost_to_go(eq, game)
    N, K = ts.shape
    valid = times[None, :] >= ts[:, :1] - 1e-12

    def interp(a):
        a = np.asarray(a, dtype=float)
        flat = a.reshape(N, K, -1)
        out = np.stack(
            [np.stack([np.interp(times, ts[i], flat[i, :, j]) for j in range(flat.shape[2])], -1) for i in range(N)]
        )
        out[~valid] = np.nan
        return out.reshape((N, times.size) + a.shape[2:])

    return dict(
        x0=np.asarray(eq.x0),
        t0=np.asarray(eq.t0),
        ts=ts,
        states=np.asarray(eq.states),
        costates=np.asarray(eq.costates),
        controls=np.asarray(eq.controls),
        converged=np.asarray(eq.converged, dtype=bool),
        values=np.asarray(eq.values),
        grid_states=interp(eq.states),
        grid_values=interp(V),
        grid_costates=interp(eq.costates),
        grid_controls=interp(eq.controls),
        grid_index=np.where(valid, 0, -1),
    )


@dataclasses.dataclass
class ActiveState:
    """Where `R` active learners stand (host-side; saved between iterations).

    - `iteration`: iterations done.
    - `pool (R, A)`: whether each acquisition-pool state is still available to each run.
    - `solutions (R,)`: BVP solutions in each run's training set (initial ones included).
    - `failed (R,)`: picked games whose solve did not converge.
    - `chosen`: per run, a list of `(pool index, t0)` of the kept games, in order.
    - `samples`: per run, the split-like dict of its kept games (`interpolated_samples`
      with the fitted `structure_y` and without `DENSE_FIELDS`), or `None` before the
      first.
    """

    iteration: int
    pool: np.ndarray
    solutions: np.ndarray
    failed: np.ndarray
    chosen: list
    samples: list


def initial_state(runs: int, pool_size: int, initial_solutions) -> ActiveState:
    """The state before the first iteration: full pools, `initial_solutions (R,)`."""
    return ActiveState(
        iteration=0,
        pool=np.ones((runs, pool_size), bool),
        solutions=np.asarray(initial_solutions, dtype=np.int64).copy(),
        failed=np.zeros(runs, np.int64),
        chosen=[[] for _ in range(runs)],
        samples=[None] * runs,
    )


def _merge(a: dict | None, b: dict) -> dict:
    if a is None:
        return b
    return {k: np.concatenate([a[k], b[k]]) for k in b}


def active_iteration(
    models,
    state: ActiveState,
    initial_sets: TrainingSet,
    validation_set: TrainingSet,
    game: AbstractGame,
    pool_x0,
    times,
    budget: int,
    *,
    seed: int,
    capacity: int,
    options: ActiveOptions = ActiveOptions(),
    train_options: TrainOptions = TrainOptions(),
    solver_options: SolverOptions | None = None,
    log=None,
):
    """One iteration of Alg. 1 for every run below `budget` (module docstring).

    **Arguments:**
    - `models`: stacked `CostateNetwork`s `(R,)`.
    - `state`: the `ActiveState` (not modified; a new one is returned).
    - `initial_sets`: the runs' initial training sets, stacked `(R,)`.
    - `validation_set`: for early stopping.
    - `game`, `pool_x0 (A, n)`, `times (S,)`: the game, acquisition pool, start times.
    - `budget`: BVP solutions per run to reach.
    - `seed`: draws are seeded by `(seed, run, iteration)`.
    - `capacity`: samples per run's training set (padding).
    - `options`, `train_options`, `solver_options`: settings.
    - `log`: optional `print`-like callable.

    **Returns:** `(models, state, history)`; `history` is `train_many`'s (or `None` if no
    run needed more data).
    """
    R, A = state.pool.shape
    pool_x0 = np.asarray(pool_x0, dtype=float)
    times = np.asarray(times, dtype=float)
    need = np.maximum(budget - state.solutions, 0)
    active = np.flatnonzero(need > 0)
    if active.size == 0:
        return models, state, None
    C = options.candidates
    draws = np.zeros((R, C), np.int64)
    for r in range(R):
        left = np.flatnonzero(state.pool[r])
        if left.size < C:
            raise ValueError(
                f"active learning: run {r}'s acquisition pool has {left.size} states left, "
                f"fewer than `candidates` = {C}"
            )
        rng = np.random.default_rng([seed, r, state.iteration])
        draws[r] = rng.choice(left, size=C, replace=False)
    scores = np.asarray(acquisition_scores_many(models, game, pool_x0[draws], times, options.steps))  # (R, C, S)
    best_t = np.argmax(scores, axis=2)  # (R, C)
    best = np.take_along_axis(scores, best_t[..., None], 2)[..., 0]
    order = np.argsort(-best, axis=1, kind="stable")
    games = []  # (run, pool index, t0)
    for r in active:
        take = order[r, : min(options.picks, need[r]) + options.spare]
        games += [(r, int(draws[r, c]), float(times[best_t[r, c]])) for c in take]
    x0 = pool_x0[[g[1] for g in games]]
    t0 = np.asarray([g[2] for g in games])
    warm = None
    if options.warm_start:
        warm = _run_warm_starts(models, game, games, x0, t0, options.picks + options.spare)
    eq = solve(game, x0, t0, warm_start=warm, options=solver_options or SolverOptions())
    fresh = interpolated_samples(eq, game, times)
    converged = fresh["converged"]
    # fitted once here, so retraining never refits (trajectory_structure reads it)
    fresh["structure_y"] = fit_costate_structure(fresh["ts"], fresh["costates"], None, game).y
    fresh = {k: v for k, v in fresh.items() if k not in DENSE_FIELDS}

    pool = state.pool.copy()
    solutions = state.solutions.copy()
    failed = state.failed.copy()
    chosen = [list(c) for c in state.chosen]
    samples = list(state.samples)
    for r in active:
        rows = [k for k, g in enumerate(games) if g[0] == r]
        pool[r, [games[k][1] for k in rows]] = False
        failed[r] += int(sum(not converged[k] for k in rows))
        keep = [k for k in rows if converged[k]][: min(options.picks, need[r])]
        if keep:
            samples[r] = _merge(samples[r], {k2: v[keep] for k2, v in fresh.items()})
            chosen[r] += [(games[k][1], games[k][2]) for k in keep]
            solutions[r] += len(keep)
    new_state = ActiveState(state.iteration + 1, pool, solutions, failed, chosen, samples)
    if log is not None:
        log(
            f"active iteration {new_state.iteration}: solved {len(games)} games "
            f"({int((~converged).sum())} not converged), solutions per run "
            f"{solutions.min()}-{solutions.max()} of {budget}"
        )
    train_sets = training_sets(initial_sets, new_state, game, times, capacity)
    models, history = train_many(models, train_sets, validation_set, train_options)
    return models, new_state, history


def _run_warm_starts(models, game, games, x0, t0, per_run: int):
    """Each picked game's warm start from its own run's network: every run's games padded
    to `per_run` (repeating its first; runs without games get the batch's first), rolled out
    in one call, the rows of the picked games taken."""
    R = model_count(models)
    xs = np.broadcast_to(x0[0], (R, per_run, x0.shape[1])).copy()
    ts = np.full((R, per_run), t0[0])
    rows = np.zeros(len(games), np.int64)
    for r in sorted({g[0] for g in games}):
        ks = [k for k, g in enumerate(games) if g[0] == r]
        pad = ks + [ks[0]] * (per_run - len(ks))
        xs[r], ts[r] = x0[pad], t0[pad]
        rows[ks] = r * per_run + np.arange(len(ks))
    warm = stacked_model_warm_start(models, game, xs, ts)
    return jax.tree.map(lambda a: a[rows], warm)


def training_sets(initial_sets: TrainingSet, state: ActiveState, game, times, capacity) -> TrainingSet:
    """Each run's initial set plus its kept solutions, stacked `(R,)`, padded to
    `capacity`."""
    R = state.pool.shape[0]
    sets = []
    for r in range(R):
        initial = jax.tree.map(lambda a: a[r], initial_sets)
        if state.samples[r] is None:
            sets.append(concatenate_sets(initial, capacity=capacity))
            continue
        extra = training_set(
            state.samples[r], game, times, structure=trajectory_structure(state.samples[r], game)
        )
        sets.append(concatenate_sets(initial, extra, capacity=capacity))
    return stack_sets(sets)
