"""The co-state structure of the intersection game's equilibria (SPEC.md: Co-state
structure; paper, Methods: "Co-state structure", "Policy structure", "Data collection").

With linear dynamics `d_i' = v_i`, `v_i' = u_i`, PMP gives (SPEC.md's sign, `u_i =
clip(lambda_i[v_i] / 2, u_min, u_max)`)

    lambda_i[d_i]' = d phi_i / d d_i,   lambda_i[d_i](T) = alpha,
    lambda_i[v_i]' = -lambda_i[d_i],    lambda_i[v_i](T) = -2 (v_i(T) - vbar),

so outside the collision zone `lambda_i[d_i]` is constant and `lambda_i[v_i]` linear. The
paper summarises each player's co-state trajectory by four numbers

    y_i = (lambda_i[v_i](T), t_in_i, t_out_i, q_i),
    lambda_i[d_i](t) = alpha - q_i 1(t >= t_in_i) + q_i 1(t >= t_out_i),
    lambda_i[v_i](t) = lambda_i[v_i](T) + int_t^T lambda_i[d_i](s) ds
                     = lambda_i[v_i](T) + alpha (T - t) - q_i max(0, t_out_i - max(t, t_in_i)).

With the softened penalty the steps are smooth and `q_i` is a least-squares fit (the
paper's `q'_i`). `fit_costate_structure` fits `y_i` to every trajectory and player by least
squares on `lambda_i[v_i]` (the quantity the control uses) over the trajectory's grid:
for fixed `(t_in, t_out)` the model is linear in `(lambda_v(T), q)`, so every pair
`t_in <= t_out` of grid points is scored in closed form (prefix sums, `O(K^2)` per
trajectory, in chunks) and the best pair kept.

Sign convention (checked on solved equilibria, docs/DATASETS.md): `q_i > 0` lowers
`lambda_i[d_i]` on `[t_in, t_out)` and so lowers `lambda_i[v_i]` before `t_out`: player
`i` is pushed back (brakes, yields). `q_i < 0` raises them: player `i` is pushed forward
(accelerates to pass first, or to get out of the other's way). In the close calls of the
softened game the step is one-sided: `lambda_i[d_i]` differs from `alpha` from the start
and returns to it once, so the fit has `t_in_i = t0` and `t_out_i` the time of the event
(the yielder's entry into its buffered zone, the first passer's exit). A step with both
ends inside `(t0, T)` is the paper's two-event pattern `{t_1, t_2}` of one player.
"""

import dataclasses

import numpy as np

from .._game import AbstractGame

AMPLITUDE_TOL = 1e-3
"""A fitted step whose effect on `lambda_i[v_i]`, `|q_i| (t_out_i - t_in_i)`, is at most this
(co-state units; half of it in m/s^2 of control) counts as no interaction: `q_i = 0`,
`t_in_i = t_out_i = T`."""

TIME_TOL = 0.05
"""`interaction_type`: a `t_in` within this many seconds of `t0` counts as `t0` (a
one-sided step)."""

NO_CLOSE_CALL, ONE_OVERTAKES_TWO, TWO_OVERTAKES_ONE, ONE_TOWARD_TWO, TWO_TOWARD_ONE = range(5)
INTERACTION_NAMES = {
    NO_CLOSE_CALL: "no close call",
    ONE_OVERTAKES_TWO: "1 overtakes 2",
    TWO_OVERTAKES_ONE: "2 overtakes 1",
    ONE_TOWARD_TWO: "1 moves toward 2, who evades",
    TWO_TOWARD_ONE: "2 moves toward 1, who evades",
}

_CHUNK_ELEMENTS = 1_000_000
"""Rows per chunk of the pair search: about this many `(t_in, t_out)` pairs at once."""


@dataclasses.dataclass(frozen=True)
class CostateStructure:
    """The fitted co-state structure of `N` trajectories of `P` players (`K` grid points).

    - `y (N, P, 4)`: per trajectory and player `(lambda_i[v_i](T), t_in_i, t_out_i, q_i)`
      (see the module docstring); `t_in`, `t_out` are grid times of the trajectory. No
      interaction: `q_i = 0`, `t_in_i = t_out_i = T`. NaN for a trajectory with non-finite
      co-states.
    - `alpha`, `horizon`: the game's `alpha` and `T` (the model's constants).
    - `t0 (N,)`: each trajectory's first grid time.
    - `rss (N, P)`: residual sum of squares of the fit of `lambda_i[v_i]` over the grid.
    - `relative_error (N, P)`: `||lambda_v_hat - lambda_v||_2 / ||lambda_v||_2` over the grid.
    - `control_error (N, K, P)`: `|u_hat - u|` at every grid point, `u_hat =
      reconstruct_controls(y, ts, game)`, `u` the `controls` given (NaN if none given).
    """

    y: np.ndarray
    alpha: float
    horizon: float
    t0: np.ndarray
    rss: np.ndarray
    relative_error: np.ndarray
    control_error: np.ndarray

    @property
    def terminal(self) -> np.ndarray:
        """`lambda_i[v_i](T)`, `(N, P)`."""
        return self.y[..., 0]

    @property
    def t_in(self) -> np.ndarray:
        return self.y[..., 1]

    @property
    def t_out(self) -> np.ndarray:
        return self.y[..., 2]

    @property
    def q(self) -> np.ndarray:
        return self.y[..., 3]

    def interaction_types(self, tol: float = AMPLITUDE_TOL, time_tol: float = TIME_TOL) -> np.ndarray:
        """`interaction_type(self.y, self.t0, ...)`, `(N,)`."""
        return interaction_type(self.y, self.t0, tol=tol, time_tol=time_tol)


def _constants(game: AbstractGame):
    from ..games._intersection import IntersectionGame

    if not isinstance(game, IntersectionGame):
        raise ValueError(
            f"co-state structure: {type(game).__name__} is not an IntersectionGame; the "
            "structure is the intersection game's (nash_jax.intersection())"
        )
    return float(np.asarray(game.alpha)), float(np.asarray(game.horizon))


def _as_y(y) -> np.ndarray:
    return np.asarray(y.y if isinstance(y, CostateStructure) else y, dtype=float)


def reconstruct_costate(y, ts, game: AbstractGame) -> tuple[np.ndarray, np.ndarray]:
    """The co-states `(lambda_i[d_i], lambda_i[v_i])` of the structure `y` on the times `ts`.

    `lambda_i[d_i](t) = alpha - q_i 1(t_in_i <= t < t_out_i)` and `lambda_i[v_i](t) =
    lambda_i[v_i](T) + alpha (T - t) - q_i max(0, t_out_i - max(t, t_in_i))`.

    **Arguments:**
    - `y`: `(..., P, 4)` rows `(lambda_i[v_i](T), t_in_i, t_out_i, q_i)`, or a
      `CostateStructure`.
    - `ts`: times `(..., K)` (batch dimensions broadcast with `y`'s).
    - `game`: the intersection game (its `alpha` and `T`).

    **Returns:** `(lambda_d, lambda_v)`, each `(..., K, P)`.
    """
    alpha, T = _constants(game)
    y = _as_y(y)
    t = np.asarray(ts, dtype=float)[..., :, None]  # (..., K, 1)
    lam_T, t_in, t_out, q = (y[..., None, :, j] for j in range(4))  # (..., 1, P)
    inside = (t >= t_in) & (t < t_out)
    lam_d = alpha - q * inside
    lam_v = lam_T + alpha * (T - t) - q * np.maximum(0.0, t_out - np.maximum(t, t_in))
    return lam_d, lam_v


def reconstruct_controls(y, ts, game: AbstractGame) -> np.ndarray:
    """The controls `u_i = clip(lambda_i[v_i] / 2, u_min_i, u_max_i)` of the structure `y`
    on the times `ts` (the intersection game's control law), `(..., K, P)`."""
    _, lam_v = reconstruct_costate(y, ts, game)
    lo = np.asarray(game.control_lower, dtype=float)
    hi = np.asarray(game.control_upper, dtype=float)
    return np.clip(0.5 * lam_v, lo, hi)


def _pair_search(t, r, free_constant=True):
    """Best `(a, b)`, `a <= b`, per row for `r ~ c + beta g_ab` (or `r ~ beta g_ab` without
    `free_constant`), `g_ab(t_k) = t_b - max(t_k, t_a)` for `k <= b` and 0 after.
    `t, r (R, K)`, with `r` centred per row when `free_constant`.

    The residual sum of squares is `sum r^2 - K S_gr^2 / det`, `det = K S_gg - S_g^2`
    (centred `r`), or `sum r^2 - S_gr^2 / S_gg`; the sums over `g` come from prefix sums
    of `1, t, t^2, r, t r`.
    """
    R, K = t.shape
    k = np.arange(K, dtype=float)
    T1, T2 = np.cumsum(t, 1), np.cumsum(t * t, 1)
    R1, TR = np.cumsum(r, 1), np.cumsum(t * r, 1)
    ta, tb = t[:, :, None], t[:, None, :]
    w = tb - ta  # t_b - t_a
    na = (k + 1)[None, :, None]  # points k <= a
    nab = (k[None, :] - k[:, None])[None]  # points a < k <= b
    dT1 = T1[:, None, :] - T1[:, :, None]
    dT2 = T2[:, None, :] - T2[:, :, None]
    Sg = na * w + nab * tb - dT1
    Sgg = na * w * w + nab * tb * tb - 2 * tb * dT1 + dT2
    Sgr = w * R1[:, :, None] + tb * (R1[:, None, :] - R1[:, :, None]) - (TR[:, None, :] - TR[:, :, None])
    if free_constant:
        det = K * Sgg - Sg * Sg
        ok = (nab >= 1) & (det > 1e-12 * K * np.maximum(Sgg, 1e-300))
        gain = np.where(ok, K * Sgr * Sgr / np.where(ok, det, 1.0), -np.inf)
    else:
        ok = (nab >= 1) & (Sgg > 0)
        gain = np.where(ok, Sgr * Sgr / np.where(ok, Sgg, 1.0), -np.inf)
    best = np.argmax(gain.reshape(R, K * K), axis=1)
    return best // K, best % K


def fit_costate_structure(
    ts,
    costates,
    controls,
    game: AbstractGame,
    *,
    tol: float = AMPLITUDE_TOL,
    terminal: str = "fit",
) -> CostateStructure:
    """Fit the structure `y_i = (lambda_i[v_i](T), t_in_i, t_out_i, q_i)` to every
    trajectory and player (module docstring).

    Least squares on `lambda_i[v_i]` over the trajectory's grid: every pair of grid times
    `t_in <= t_out` is scored in closed form (the model is linear in `(lambda_v(T), q)`
    once the pair is fixed) and the best kept, its `(lambda_v(T), q)` the least-squares
    solution. A fit whose step changes `lambda_i[v_i]` by at most `tol`
    (`|q| (t_out - t_in) <= tol`) is the no-interaction case: `q = 0`, `t_in = t_out = T`,
    `lambda_v(T)` the least-squares constant. With `terminal="fit"` (default)
    `lambda_v(T)` is fitted with `q`; with `terminal="observed"` it is the trajectory's
    last co-state `lambda_i[v_i](t_K) = -2 (v_i(T) - vbar)` and only `q` is fitted.

    **Arguments:**
    - `ts`: time grids `(N, K)` (e.g. `Equilibria.ts` or a shard's `ts`).
    - `costates`: `(N, K, P, n)`, player `i`'s co-state on the joint state
      (`Equilibria.costates`).
    - `controls`: `(N, K, P)` equilibrium controls, for `control_error`; or `None`.
    - `game`: the intersection game (`alpha`, `T`, `player_states`, control bounds).
    - `tol`: the no-interaction threshold (default `AMPLITUDE_TOL`).
    - `terminal`: `"fit"` or `"observed"` (above).

    **Returns:** a `CostateStructure`.
    """
    alpha, T = _constants(game)
    if terminal not in ("fit", "observed"):
        raise ValueError(f"fit_costate_structure: `terminal` must be 'fit' or 'observed', got {terminal!r}")
    free = terminal == "fit"
    ts = np.asarray(ts, dtype=float)
    costates = np.asarray(costates, dtype=float)
    if ts.ndim != 2 or costates.ndim != 4 or costates.shape[:2] != ts.shape:
        raise ValueError(
            f"fit_costate_structure: need ts (N, K) and costates (N, K, P, n), got "
            f"{ts.shape} and {costates.shape}"
        )
    N, K = ts.shape
    P = costates.shape[2]
    if P != game.n_players:
        raise ValueError(f"fit_costate_structure: costates have {P} players, the game {game.n_players}")
    lam_v = _speed_costates(costates, game)  # (N, K, P)

    # rows = (trajectory, player)
    t_rows = np.repeat(ts, P, axis=0)  # (N P, K)
    v_rows = lam_v.transpose(0, 2, 1).reshape(N * P, K)
    finite = np.all(np.isfinite(v_rows), axis=1) & np.all(np.isfinite(t_rows), axis=1)
    r = v_rows - alpha * (T - t_rows)
    r = np.where(finite[:, None], r, 0.0)
    if free:
        rbar = r.mean(axis=1)
    else:
        rbar = r[:, -1].copy()  # the last grid point's lambda_v (its alpha (T - t) is ~0)
    rc = r - rbar[:, None]

    a = np.zeros(N * P, dtype=np.int64)
    b = np.zeros(N * P, dtype=np.int64)
    chunk = max(1, _CHUNK_ELEMENTS // (K * K))
    for s in range(0, N * P, chunk):
        a[s : s + chunk], b[s : s + chunk] = _pair_search(t_rows[s : s + chunk], rc[s : s + chunk], free)

    rows = np.arange(N * P)
    t_a, t_b = t_rows[rows, a], t_rows[rows, b]
    g = np.where(np.arange(K)[None, :] <= b[:, None], t_b[:, None] - np.maximum(t_rows, t_a[:, None]), 0.0)
    gc = g - g.mean(axis=1, keepdims=True) if free else g
    den = np.sum(gc * gc, axis=1)
    beta = np.where(den > 0, np.sum(gc * rc, axis=1) / np.where(den > 0, den, 1.0), 0.0)
    c = rbar - beta * g.mean(axis=1) if free else rbar
    none = (np.abs(beta) * (t_b - t_a) <= tol) | (b <= a)
    q = np.where(none, 0.0, -beta)
    lam_T = np.where(none, rbar, c)
    t_in = np.where(none, T, t_a)
    t_out = np.where(none, T, t_b)
    y = np.stack([lam_T, t_in, t_out, q], axis=-1)
    y[~finite] = np.nan
    y = y.reshape(N, P, 4)

    return _structure(y, ts, lam_v, controls, game)


def _speed_costates(costates, game: AbstractGame) -> np.ndarray:
    """`lambda_i[v_i]` of co-states `(N, K, P, n)`, `(N, K, P)`."""
    v_index = [ps[1] for ps in game.player_states]
    return np.stack([costates[:, :, i, v_index[i]] for i in range(len(v_index))], axis=-1)


def _structure(y, ts, lam_v, controls, game: AbstractGame) -> CostateStructure:
    """The `CostateStructure` of the structures `y (N, P, 4)` of trajectories with speed
    co-states `lam_v (N, K, P)` on `ts (N, K)`: the reconstruction errors."""
    alpha, T = _constants(game)
    N, K, P = lam_v.shape
    _, lv_hat = reconstruct_costate(y, ts, game)  # (N, K, P)
    resid = lv_hat - lam_v
    rss = np.sum(resid**2, axis=1)
    norm = np.sqrt(np.sum(lam_v**2, axis=1))
    relative = np.sqrt(rss) / np.where(norm > 0, norm, 1.0)
    if controls is None:
        control_error = np.full((N, K, P), np.nan)
    else:
        controls = np.asarray(controls, dtype=float)
        control_error = np.abs(reconstruct_controls(y, ts, game) - controls)
    return CostateStructure(
        y=y,
        alpha=alpha,
        horizon=T,
        t0=ts[:, 0].copy(),
        rss=rss,
        relative_error=relative,
        control_error=control_error,
    )


def interaction_type(y, t0=0.0, *, tol: float = AMPLITUDE_TOL, time_tol: float = TIME_TOL) -> np.ndarray:
    """The paper's five interaction types of two-player structures `y`.

    A player interacts when its step changes `lambda_i[v_i]` by more than `tol`:
    `|q_i| (t_out_i - t_in_i) > tol`. Its step is two-sided when `t_in_i > t0 + time_tol`
    (both ends of the window inside the horizon: the paper's `T_i = {t_1, t_2}`), else
    one-sided (`T_i = {t_out_i}`). With `q_i > 0` player `i` is pushed back (yields),
    with `q_i < 0` pushed forward (module docstring). The player who passes the zone
    first is the one pushed forward or, if only the other interacts, the one not pushed
    back.

    - `0` no close call: neither player interacts.
    - `1` "1 overtakes 2": only player 1 interacts, two-sided, `q_1 < 0` (player 1 is
      pushed through the zone while player 2 occupies it).
    - `2` "2 overtakes 1": the same with the players swapped.
    - `3` "1 moves toward 2, who evades": player 2 passes first: `q_1 > 0` and `q_2 < 0`;
      or only one interacts, one-sided or yielding (`q_1 > 0` or `q_2 < 0`).
    - `4` "2 moves toward 1, who evades": player 1 passes first: `q_1 < 0` and `q_2 > 0`;
      or only one interacts, one-sided or yielding (`q_2 > 0` or `q_1 < 0`).

    When both interact with the same sign (not seen on solved equilibria, see
    docs/DATASETS.md), the player with the larger effect `|q_i| (t_out_i - t_in_i)`
    decides as if it interacted alone.

    **Arguments:**
    - `y`: `(..., 2, 4)` structures, or a `CostateStructure`.
    - `t0`: each trajectory's initial time, broadcast with `y[..., 0, 0]`.
    - `tol`, `time_tol`: thresholds (defaults `AMPLITUDE_TOL`, `TIME_TOL`).

    **Returns:** int array `y.shape[:-2]` with values in 0..4 (NaN structures give 0).
    """
    if isinstance(y, CostateStructure):
        t0 = y.t0
    y = _as_y(y)
    if y.shape[-2:] != (2, 4):
        raise ValueError(f"interaction_type: two-player structures (..., 2, 4) needed, got {y.shape}")
    t0 = np.asarray(t0, dtype=float)
    t_in, t_out, q = y[..., 1], y[..., 2], y[..., 3]
    effect = np.abs(q) * (t_out - t_in)
    active = np.nan_to_num(effect) > tol
    two_sided = t_in > t0[..., None] + time_tol
    q1, q2 = q[..., 0], q[..., 1]
    a1, a2 = active[..., 0], active[..., 1]

    def alone(i):
        """The type when only player `i` (0 or 1) interacts."""
        qi = q[..., i]
        if i == 0:
            return np.where(two_sided[..., 0] & (qi < 0), ONE_OVERTAKES_TWO,
                            np.where(qi > 0, ONE_TOWARD_TWO, TWO_TOWARD_ONE))  # fmt: skip
        return np.where(two_sided[..., 1] & (qi < 0), TWO_OVERTAKES_ONE,
                        np.where(qi > 0, TWO_TOWARD_ONE, ONE_TOWARD_TWO))  # fmt: skip

    both = np.where(
        (q1 > 0) & (q2 < 0),
        ONE_TOWARD_TWO,
        np.where(
            (q1 < 0) & (q2 > 0),
            TWO_TOWARD_ONE,
            np.where(np.nan_to_num(effect[..., 0]) >= np.nan_to_num(effect[..., 1]), alone(0), alone(1)),
        ),
    )
    out = np.where(a1 & a2, both, np.where(a1, alone(0), np.where(a2, alone(1), NO_CLOSE_CALL)))
    return out.astype(np.int64)


def structure_report(
    structure: CostateStructure,
    mask=None,
    *,
    control_tol: float = 0.2,
    sample_index=None,
) -> dict:
    """Summary numbers of a fit.

    - `median_relative_error`: median over (trajectory, player) of `relative_error`.
    - `control_match`: fraction of samples (trajectory, grid point) where every player's
      reconstructed control is within `control_tol` of the equilibrium control.
    - `control_match_per_player`: the same per player, `(P,)`.
    - `types`: count of each `interaction_type` (two players only).

    **Arguments:**
    - `structure`: from `fit_costate_structure` (with `controls` given).
    - `mask`: `(N,)` trajectories to include (e.g. `Equilibria.converged`); default all.
    - `control_tol`: m/s^2 (default 0.2).
    - `sample_index`: grid indices to count as samples (e.g. the paper's T0, every 10th
      point of the 301-point grid), `(S,)` for every trajectory or `(N, S)` per trajectory
      (a loaded split's `grid_index`); default every grid point.
    """
    N = structure.y.shape[0]
    mask = np.ones(N, bool) if mask is None else np.asarray(mask, bool)
    err = structure.control_error
    if sample_index is not None:
        index = np.asarray(sample_index)
        if index.ndim == 2:
            err = np.take_along_axis(err, index[:, :, None], axis=1)
        else:
            err = err[:, index]
    err = err[mask]
    ok = err <= control_tol
    out = {
        "trajectories": int(mask.sum()),
        "median_relative_error": float(np.median(structure.relative_error[mask])),
        "control_match": float(np.mean(np.all(ok, axis=-1))),
        "control_match_per_player": np.mean(ok, axis=(0, 1)).tolist(),
        "max_control_error": float(np.max(err)) if err.size else float("nan"),
    }
    if structure.y.shape[1] == 2:
        types = structure.interaction_types()[mask]
        out["types"] = {INTERACTION_NAMES[k]: int(np.sum(types == k)) for k in INTERACTION_NAMES}
    return out


def restrict_structure(y, t, horizon: float) -> np.ndarray:
    """The structure of the same co-state trajectory restricted to `[t, T]`: the target
    of a sample taken at time `t` of a trajectory with structure `y`.

    On `s >= t` the reconstruction is unchanged by `t_in -> max(t_in, t)`; a step that has
    ended by `t` (`t_out <= t`) is no interaction from `t` on (`q = 0`, `t_in = t_out = T`).

    **Arguments:**
    - `y`: `(..., P, 4)` rows `(lambda_i[v_i](T), t_in_i, t_out_i, q_i)`.
    - `t`: sample times, broadcasting with `y[..., 0, 0]` (e.g. `(N, S)` against
      `y (N, 1, P, 4)`).
    - `horizon`: the game's `T`.

    **Returns:** `(..., P, 4)`, the restricted structures.
    """
    y = np.array(_as_y(y), dtype=float)
    t = np.asarray(t, dtype=float)[..., None]
    lam_T, t_in, t_out, q = (y[..., j] for j in range(4))
    lam_T, t_in, t_out, q, t = np.broadcast_arrays(lam_T, t_in, t_out, q, t)
    over = t_out <= t
    return np.stack(
        [
            lam_T,
            np.where(over, horizon, np.maximum(t_in, t)),
            np.where(over, horizon, t_out),
            np.where(over, 0.0, q),
        ],
        axis=-1,
    )


def split_structure(split: dict, game: AbstractGame) -> CostateStructure:
    """The `CostateStructure` of a loaded split's trajectories, with its reconstruction
    errors: from the stored `structure_y` where the shards hold it (datasets of format
    `nash_jax.dataset/2`; the errors are recomputed from it, which is cheap), else
    `fit_costate_structure` on the split's `ts`, `costates`, `controls` (one fit per
    trajectory; docs/DATASETS.md, 'Storage format').

    **Arguments:**
    - `split`: a split of `load_dataset` (`ds["train"]`).
    - `game`: the intersection game.

    **Returns:** a `CostateStructure` (`control_error` against the stored controls).
    """
    if "structure_y" not in split:
        return fit_costate_structure(split["ts"], split["costates"], split["controls"], game)
    ts = np.asarray(split["ts"], dtype=float)
    lam_v = _speed_costates(np.asarray(split["costates"], dtype=float), game)
    y = np.asarray(split["structure_y"], dtype=float)
    return _structure(y, ts, lam_v, split["controls"], game)


def trajectory_structure(split: dict, game: AbstractGame) -> np.ndarray:
    """The fitted structure `y (N, P, 4)` of a loaded split's trajectories: the stored
    `structure_y` where the shards hold it, else `fit_costate_structure` on the split's
    `ts`, `costates` (one fit per trajectory; docs/DATASETS.md, 'Storage format').

    **Arguments:**
    - `split`: a split of `load_dataset` (`ds["train"]`).
    - `game`: the intersection game.

    **Returns:** `(N, P, 4)`.
    """
    if "structure_y" in split:
        return np.asarray(split["structure_y"], dtype=float)
    return fit_costate_structure(split["ts"], split["costates"], None, game).y
