"""The value network and the co-state network of the paper's case study (SPEC.md: "Value
network", "Co-state network"; docs/LEARNING.md).

Both map `(x, t)` to a current co-state estimate `lambda_hat (P, n)` in SPEC.md's sign
convention (`H_i = lambda_i^T f - l_i`, `u_i = clip(lambda_i[v_i] / 2, u_min, u_max)`):

- `ValueNetwork`: `V_hat = eta mu + (1 - eta) nu` (`mu`, `nu`:
  `fc5-(fc16-tanh)x3-(fc2-tanh)`), co-states `lambda_hat = -grad_x V_hat` by autodiff. The
  gate `eta = sigmoid(k (max_i d_i - d_out))` is ~1 once the leading player is past the
  collision zone's far edge `d_out = R/2 + W/2 + L` (`k = gamma` of the game, per metre).
- `CostateNetwork`: `fc5-(fc16-tanh)x3-(fc(4P))`, the normalised structure
  `y_i = (lambda_i[v_i](T), t_in_i, t_out_i, q_i)` of the co-state trajectory from `t` on;
  the co-states are rebuilt from `y` (`structured_costate`).

Inputs `(x, t)` and outputs are normalised inside the model (`Normalisation`, fitted from a
`TrainingSet`, never trained). Models are float32.
"""

import abc
import dataclasses
import functools
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from .._game import AbstractGame
from ._columns import mlp_columns
from ._normalisation import DTYPE, Normalisation, identity, min_max, standardise
from ._samples import TrainingSet
from ._structured_costate import structured_costate


@dataclasses.dataclass(frozen=True)
class GameConstants:
    """The constants of the intersection game a model holds (hashable: a static argument
    of the compiled constructors)."""

    player_states: tuple[tuple[int, ...], ...]
    alpha: float
    horizon: float
    zone: tuple[float, float]
    gamma: float
    control_span: float


def require_intersection(game, caller: str) -> None:
    """`ValueError` naming `caller` unless `game` is an `IntersectionGame`: the learning
    layer's networks, closed loop and acquisition are built on that game's structure (its
    collision zone, its co-state form, its double-integrator dynamics; docs/GAMES.md,
    "What each layer needs from a game")."""
    from ..games._intersection import IntersectionGame

    if not isinstance(game, IntersectionGame):
        raise ValueError(
            f"{caller}: the learning layer is built on the intersection game's structure "
            "(collision zone, co-state form, double-integrator dynamics; docs/GAMES.md), got "
            f"a {type(game).__name__}"
        )


def game_constants(game) -> GameConstants:
    """`GameConstants` of the intersection game (concrete arrays needed)."""
    if isinstance(game, GameConstants):
        return game
    require_intersection(game, "policy models")
    lo, hi = (float(np.asarray(a)) for a in game.collision_zone())
    return GameConstants(
        player_states=tuple(tuple(int(i) for i in ps) for ps in game.player_states),
        alpha=float(np.asarray(game.alpha)),
        horizon=float(np.asarray(game.horizon)),
        zone=(lo, hi),
        gamma=float(np.asarray(game.gamma)),
        control_span=float(np.max(np.asarray(game.control_upper) - np.asarray(game.control_lower))),
    )


def _compiled(method):
    """Compile a per-point method with `eqx.filter_jit` (one program per model structure;
    Python numbers and numpy arrays are made arrays first so they are traced, not static).
    Inside a transformation the compiled call is inlined."""
    jitted = eqx.filter_jit(method)

    @functools.wraps(method)
    def wrapper(self, *args):
        args = tuple(jnp.asarray(a, DTYPE) if isinstance(a, (int, float, np.ndarray, np.number)) else a for a in args)
        return jitted(self, *args)

    return wrapper


def _input_norm(train_set):
    return standardise(_input_rows(train_set), train_set.weight)


def _structure_norm(train_set, P):
    return standardise(train_set.structure.reshape(-1, 4 * P), train_set.weight)


def _inputs(x, t):
    x = jnp.asarray(x, DTYPE)
    t = jnp.asarray(t, DTYPE)
    return jnp.concatenate([x, t[None]])


def _input_rows(data):
    """The inputs `(x, t)` of every sample of `data` (`_inputs`), one row each: `(S, n + 1)`."""
    return jax.vmap(_inputs)(data.x, data.t)


def _input_columns(norm, data):
    """The normalised inputs `(x, t)` of every sample of `data`, one column each:
    `(n + 1, S)`."""
    return norm.normalise(_input_rows(data)).T


def _identity(a):
    return a


def _mlp(in_size, out_size, width, depth, final, key):
    """`eqx.nn.MLP` with `tanh` hidden activations and equinox's default initialisation
    (weights and biases uniform in `+-1/sqrt(fan_in)`), drawn with one `uniform` call
    (one PRNG program instead of one per array: much faster to compile)."""
    skeleton = eqx.filter_eval_shape(
        lambda: eqx.nn.MLP(in_size, out_size, width, depth, activation=jnp.tanh, final_activation=final,
                           dtype=DTYPE, key=jax.random.key(0))  # fmt: skip
    )
    layers = skeleton.layers
    sizes = [layer.weight.size + layer.bias.size for layer in layers]
    draw = jax.random.uniform(key, (sum(sizes),), DTYPE, -1.0, 1.0)
    arrays, start = [], 0
    for layer, size in zip(layers, sizes):
        lim = 1.0 / float(np.sqrt(layer.in_features))
        w = draw[start : start + layer.weight.size].reshape(layer.weight.shape) * lim
        b = draw[start + layer.weight.size : start + size] * lim
        arrays += [w, b]
        start += size
    return eqx.tree_at(
        lambda m: [a for layer in m.layers for a in (layer.weight, layer.bias)], skeleton, arrays,
    )


class AbstractPolicyModel(eqx.Module):
    """A learned equilibrium policy: `(x, t) -> lambda_hat (P, n)` and the controls it sets.

    Concrete models provide `costate`, `training_loss` and `validation_error`, and hold
    `input_norm` (the `(x, t)` normalisation) and the static `player_states`.
    """

    kind: ClassVar[str]
    input_norm: eqx.AbstractVar[Normalisation]
    player_states: eqx.AbstractVar[tuple[tuple[int, ...], ...]]

    @abc.abstractmethod
    def costate(self, x: Float[ArrayLike, " state"], t: Float[ArrayLike, ""]) -> Float[Array, "players state"]:
        """The current co-state estimate `lambda_hat (P, n)` at `(x, t)` (SPEC.md's sign)."""

    @_compiled
    def controls(self, x: Float[ArrayLike, " state"], t: Float[ArrayLike, ""], game: AbstractGame) -> Float[Array, " players"]:
        """`u_i = clip(0.5 lambda_hat_i[v_i], u_min_i, u_max_i)` (SPEC.md: closed loop).

        **Arguments:** `x (n,)`, `t ()`, `game` (its control bounds).

        **Returns:** `(P,)` float32 controls.
        """
        lam = self.costate(x, t)
        P = len(self.player_states)
        v = np.asarray([ps[1] for ps in self.player_states])
        lam_v = lam[np.arange(P), v]
        lo = jnp.asarray(game.control_lower, DTYPE)
        hi = jnp.asarray(game.control_upper, DTYPE)
        return jnp.clip(0.5 * lam_v, lo, hi)

    def warm_start(self, game: AbstractGame, x0: Float[ArrayLike, "N n"], t0=0.0):
        """`nash_jax.learn.model_warm_start(self, game, x0, t0)`: the model's predicted
        trajectories from each state, as a `WarmStart`; what lets
        `solve(game, x0, t0, warm_start=model)` take the model itself."""
        from ._warm_start import model_warm_start

        return model_warm_start(self, game, x0, t0)

    def loss_targets(self, data: TrainingSet):
        """Constants of `training_loss` on `data` that do not depend on the trained arrays
        (a pytree, or `None`). The training loop computes them once per compiled chunk,
        outside its epoch loop, and passes them back as `targets`."""
        return None

    @abc.abstractmethod
    def training_loss(self, data: TrainingSet, trajectory_weight: float, targets=None) -> Float[Array, ""]:
        """The full-batch training loss on the weighted samples of `data` (`targets`:
        `loss_targets(data)`, computed here when `None`)."""

    @abc.abstractmethod
    def validation_error(self, data: TrainingSet) -> Float[Array, ""]:
        """The early-stopping error on the weighted samples of `data` (lower is better)."""


def _weighted_mean(per_sample, weight):
    return jnp.sum(weight * per_sample) / jnp.maximum(jnp.sum(weight), 1.0)


class ValueNetwork(AbstractPolicyModel):
    """`V_hat(x, t) = eta(x) mu(x, t) + (1 - eta(x)) nu(x, t)` for all players (module
    docstring); co-states `-grad_x V_hat`.

    Normalisation: inputs standardised; each player's value mapped from the training
    range `[min, max]` onto `[-0.9, 0.9]` (inside the `tanh` output).
    """

    kind: ClassVar[str] = "value"
    mu: eqx.nn.MLP
    nu: eqx.nn.MLP
    input_norm: Normalisation
    value_norm: Normalisation
    player_states: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    gate_edge: float = eqx.field(static=True)
    gate_sharpness: float = eqx.field(static=True)

    def __init__(
        self,
        game: AbstractGame,
        train_set: TrainingSet | None = None,
        *,
        key: PRNGKeyArray,
        width: int = 16,
        depth: int = 3,
    ):
        """**Arguments:**
        - `game`: the intersection game (players, collision zone, `gamma`), or its
          `GameConstants`.
        - `train_set`: fits the normalisation (weighted samples); `None`: identity.
        - `key`: PRNG key of the initial weights.
        - `width`, `depth`: hidden layer width and count (paper: 16, 3).
        """
        c = game_constants(game)
        P = len(c.player_states)
        k_mu, k_nu = jax.random.split(key)
        n_in = 2 * P + 1
        self.mu = _mlp(n_in, P, width, depth, jnp.tanh, k_mu)
        self.nu = _mlp(n_in, P, width, depth, jnp.tanh, k_nu)
        self.input_norm, self.value_norm = identity(n_in), identity(P)
        if train_set is not None:
            self.input_norm, self.value_norm = _input_norm(train_set), min_max(train_set.values, train_set.weight)
        self.player_states = c.player_states
        self.gate_edge = c.zone[1]
        self.gate_sharpness = c.gamma

    def _fit(self, train_set):
        return _input_norm(train_set), min_max(train_set.values, train_set.weight)

    def fitted(self, train_set: TrainingSet) -> "ValueNetwork":
        """A copy with the normalisation fitted to `train_set` (weights unchanged)."""
        return eqx.tree_at(lambda m: (m.input_norm, m.value_norm), self, self._fit(train_set))

    @_compiled
    def gate(self, x: Float[ArrayLike, " state"]) -> Float[Array, ""]:
        """`eta(x) = sigmoid(k (max_i d_i - d_out))`: ~1 once a player is past the zone."""
        x = jnp.asarray(x, DTYPE)
        d = x[np.asarray([ps[0] for ps in self.player_states])]
        return jax.nn.sigmoid(self.gate_sharpness * (jnp.max(d) - self.gate_edge))

    def normalised_value(self, x, t) -> Float[Array, " players"]:
        """The network output before de-normalisation, `(P,)` in `(-1, 1)`."""
        z = self.input_norm.normalise(_inputs(x, t))
        eta = self.gate(x)
        return eta * self.mu(z) + (1.0 - eta) * self.nu(z)

    @_compiled
    def value(self, x: Float[ArrayLike, " state"], t: Float[ArrayLike, ""]) -> Float[Array, " players"]:
        """`V_hat_i(x, t)` of every player, `(P,)`."""
        return self.value_norm.denormalise(self.normalised_value(x, t))

    @_compiled
    def costate(self, x, t):
        """`-d V_hat_i / d x`, `(P, n)` (SPEC.md's sign)."""
        return -jax.jacrev(self.value)(jnp.asarray(x, DTYPE), t)

    @_compiled
    def controls(self, x, t, game):
        """`u_i = clip(-0.5 dV_hat_i / dv_i, u_min_i, u_max_i)`: the same as the base class's
        from `costate`, computing only the derivatives the controls use (one forward-mode
        JVP per player along its own speed, instead of the full reverse-mode Jacobian)."""
        x = jnp.asarray(x, DTYPE)
        P = len(self.player_states)
        v = np.asarray([ps[1] for ps in self.player_states])
        tangents = jnp.eye(x.shape[0], dtype=DTYPE)[v]  # (P, n)
        dv = jax.vmap(lambda e: jax.jvp(lambda y: self.value(y, t), (x,), (e,))[1])(tangents)  # (P, P)
        lam_v = -dv[np.arange(P), np.arange(P)]
        lo = jnp.asarray(game.control_lower, DTYPE)
        hi = jnp.asarray(game.control_upper, DTYPE)
        return jnp.clip(0.5 * lam_v, lo, hi)

    def training_loss(self, data, trajectory_weight=0.0, targets=None):
        """Mean squared error of the normalised values (`trajectory_weight`, `targets`
        unused)."""
        del trajectory_weight, targets
        return self.validation_error(data)

    def validation_error(self, data):
        """Mean over samples and players of the squared error of the normalised values."""
        pred = self._value_columns(data)  # (P, S)
        target = self.value_norm.normalise(data.values).T
        return _weighted_mean(jnp.mean((pred - target) ** 2, axis=0), data.weight)

    def _value_columns(self, data):
        """`normalised_value` of every sample, one column each: `(P, S)` (`mlp_columns`)."""
        z = _input_columns(self.input_norm, data)
        eta = jax.vmap(self.gate)(data.x)  # (S,)
        return eta * mlp_columns(self.mu, z) + (1.0 - eta) * mlp_columns(self.nu, z)


class CostateNetwork(AbstractPolicyModel):
    """`(x, t) -> y (P, 4)`, the structure of the co-state trajectory from `t` on (module
    docstring), rebuilt into co-states with `structured_costate`.

    Normalisation: inputs and each of the `4P` structure entries standardised.
    """

    kind: ClassVar[str] = "costate"
    net: eqx.nn.MLP
    input_norm: Normalisation
    structure_norm: Normalisation
    player_states: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    alpha: float = eqx.field(static=True)
    horizon: float = eqx.field(static=True)
    costate_scale: float = eqx.field(static=True)

    def __init__(
        self,
        game: AbstractGame,
        train_set: TrainingSet | None = None,
        *,
        key: PRNGKeyArray,
        width: int = 16,
        depth: int = 3,
    ):
        """**Arguments:**
        - `game`: the intersection game (players, `alpha`, `T`, control bounds), or its
          `GameConstants`.
        - `train_set`: fits the normalisation (weighted samples); `None`: identity.
        - `key`: PRNG key of the initial weights.
        - `width`, `depth`: hidden layer width and count (paper: 16, 3).
        """
        c = game_constants(game)
        P = len(c.player_states)
        n_in = 2 * P + 1
        self.net = _mlp(n_in, 4 * P, width, depth, _identity, key)
        self.player_states = c.player_states
        self.alpha = c.alpha
        self.horizon = c.horizon
        # the change of lambda_v that moves u = lambda_v / 2 across twice its box
        self.costate_scale = 4.0 * c.control_span
        self.input_norm, self.structure_norm = identity(n_in), identity(4 * P)
        if train_set is not None:
            self.input_norm, self.structure_norm = _input_norm(train_set), _structure_norm(train_set, P)

    def _fit(self, train_set):
        return _input_norm(train_set), _structure_norm(train_set, len(self.player_states))

    def fitted(self, train_set: TrainingSet) -> "CostateNetwork":
        """A copy with the normalisation fitted to `train_set` (weights unchanged)."""
        return eqx.tree_at(lambda m: (m.input_norm, m.structure_norm), self, self._fit(train_set))

    def normalised_structure(self, x, t) -> Float[Array, " 4P"]:
        """The network output, `(4P,)` (normalised `y`, player-major)."""
        return self.net(self.input_norm.normalise(_inputs(x, t)))

    @_compiled
    def structure(self, x: Float[ArrayLike, " state"], t: Float[ArrayLike, ""]) -> Float[Array, "players 4"]:
        """The predicted structure `y (P, 4)`, rows `(lambda_i[v_i](T), t_in_i, t_out_i,
        q_i)`, de-normalised (not clipped)."""
        P = len(self.player_states)
        return self.structure_norm.denormalise(self.normalised_structure(x, t)).reshape(P, 4)

    def _clipped(self, y, t):
        """`t_in` clipped to `[t, T]` and `t_out` to `[t_in, T]` (the restricted structure's
        domain)."""
        t = jnp.asarray(t, DTYPE)
        t_in = jnp.clip(y[:, 1], t, self.horizon)
        t_out = jnp.clip(y[:, 2], t_in, self.horizon)
        return jnp.stack([y[:, 0], t_in, t_out, y[:, 3]], axis=1)

    @_compiled
    def costate_trajectory(
        self, x: Float[ArrayLike, " state"], t: Float[ArrayLike, ""], times: Float[ArrayLike, " K"]
    ) -> tuple[Float[Array, "K players"], Float[Array, "K players"]]:
        """The predicted co-state trajectory `(lambda_d, lambda_v)`, each `(K, P)`, on
        `times` (meaningful for `times >= t`), from `structure(x, t)` with `t_in` clipped
        to `[t, T]` and `t_out` to `[t_in, T]`."""
        y = self._clipped(self.structure(x, t), t)
        times = jnp.asarray(times, DTYPE)
        return jax.vmap(lambda s: structured_costate(y, s, self.alpha, self.horizon))(times)

    @_compiled
    def costate(self, x, t):
        """Player `i`'s own entries `(d_i, v_i)` of row `i` rebuilt from the (clipped)
        structure at time `t`; the entries on other players' states are 0."""
        y = self._clipped(self.structure(x, t), t)
        lam_d, lam_v = structured_costate(y, jnp.asarray(t, DTYPE), self.alpha, self.horizon)
        P = len(self.player_states)
        n = 2 * P
        d = np.asarray([ps[0] for ps in self.player_states])
        v = np.asarray([ps[1] for ps in self.player_states])
        out = jnp.zeros((P, n), DTYPE)
        return out.at[np.arange(P), d].set(lam_d).at[np.arange(P), v].set(lam_v)

    def _lambda_v_on(self, y, times):
        """`lambda_i[v_i]` of one structure `y (P, 4)` on `times (K,)`, `(P, K)`."""
        return structured_costate(y[:, :, None], times, self.alpha, self.horizon)[1]

    def _structure_columns(self, data):
        """The normalised structure of every sample, one column each: `(4P, S)`
        (`mlp_columns`; the same numbers as `vmap(normalised_structure)`, transposed)."""
        return mlp_columns(self.net, _input_columns(self.input_norm, data))

    def _trajectory_error(self, data, columns, truth, scale):
        """Per sample, the mean over players and grid times `>= t` of the squared error,
        in units of `scale`, of the `lambda_i[v_i]` rebuilt from the normalised structure
        `columns (4P, S)` (clipped as `costate_trajectory` clips it) against
        `truth (S, P, K)`: `(S,)`. (Times on the minor axis: with `P = 2` there, XLA's CPU
        loops vectorise poorly; docs/LEARNING.md, "Compiled loop".)"""
        P = len(self.player_states)
        mask = (data.times[None, :] >= data.t[:, None] - 1e-4).astype(DTYPE)  # (S, K)
        y = self.structure_norm.denormalise(columns.T).reshape(-1, P, 4)
        pred = jax.vmap(lambda y, t: self._lambda_v_on(self._clipped(y, t), data.times))(y, data.t)
        diff = (pred - truth) / scale  # (S, P, K)
        return jnp.sum(mask[:, None, :] * diff**2, axis=(1, 2)) / jnp.maximum(P * jnp.sum(mask, 1), 1.0)

    def loss_targets(self, data):
        """The `lambda_i[v_i]` trajectories `(S, P, K)` rebuilt from the samples' true
        structure (the trajectory term's target)."""
        return jax.vmap(lambda y: self._lambda_v_on(y, data.times))(data.structure)

    def training_loss(self, data, trajectory_weight=1.0, targets=None):
        """Mean squared error of the normalised structure (over the `4P` entries) plus
        `trajectory_weight` times the mean squared error of the rebuilt `lambda_i[v_i]` on
        the grid times `>= t`, in units of `costate_scale` (the target, `targets`, is
        rebuilt from the sample's true structure: `loss_targets`)."""
        P = len(self.player_states)
        pred = self._structure_columns(data)  # (4P, S)
        target = self.structure_norm.normalise(data.structure.reshape(-1, 4 * P)).T
        loss = _weighted_mean(jnp.mean((pred - target) ** 2, axis=0), data.weight)
        if trajectory_weight:
            truth = self.loss_targets(data) if targets is None else targets
            per = self._trajectory_error(data, pred, truth, self.costate_scale)
            loss = loss + trajectory_weight * _weighted_mean(per, data.weight)
        return loss

    def validation_error(self, data):
        """Mean squared error (co-state units) of the predicted `lambda_i[v_i]` trajectory
        against the BVP's on the grid times `>= t` (`data.trajectory`; where a set has none,
        against the trajectory rebuilt from the true structure)."""
        if data.trajectory is not None:
            truth = jnp.swapaxes(data.trajectory, 1, 2)  # (S, K, P) -> (S, P, K)
        else:
            truth = self.loss_targets(data)
        per = self._trajectory_error(data, self._structure_columns(data), truth, 1.0)
        return _weighted_mean(per, data.weight)


_KINDS: dict[str, type] = {ValueNetwork.kind: ValueNetwork, CostateNetwork.kind: CostateNetwork}


def model_class(kind: str) -> type:
    """The model class of `kind` (`"value"` or `"costate"`)."""
    if kind not in _KINDS:
        raise ValueError(f"model kind must be one of {sorted(_KINDS)}, got {kind!r}")
    return _KINDS[kind]


@eqx.filter_jit
def _build(cls, constants, key, width, depth):
    return cls(constants, None, key=key, width=width, depth=depth)


@eqx.filter_jit
def _build_many(cls, constants, keys, width, depth):
    return eqx.filter_vmap(lambda k: cls(constants, None, key=k, width=width, depth=depth))(keys)


@eqx.filter_jit
def _fit(model, train_set):
    return model.fitted(train_set)


@eqx.filter_jit
def _fit_many(models, train_sets):
    return eqx.filter_vmap(lambda m, s: m.fitted(s))(models, train_sets)


def make_model(
    kind: str,
    game: AbstractGame,
    train_set: TrainingSet | None,
    key: PRNGKeyArray,
    *,
    width: int = 16,
    depth: int = 3,
) -> AbstractPolicyModel:
    """`ValueNetwork(game, train_set, key=key)` or `CostateNetwork(...)` by `kind`
    (`"value"`, `"costate"`), built in one compiled call.

    **Arguments:** `kind`; `game`; `train_set` (fits the normalisation; `None`: identity);
    `key`; `width`, `depth` of the hidden layers.

    **Returns:** one unstacked model.
    """
    model = _build(model_class(kind), game_constants(game), key, width, depth)
    return model if train_set is None else _fit(model, train_set)


def make_models(
    kind: str,
    game: AbstractGame,
    train_sets: TrainingSet | None,
    keys: PRNGKeyArray,
    *,
    width: int = 16,
    depth: int = 3,
) -> AbstractPolicyModel:
    """`R` models built under `vmap`, one per stacked training set (leading run axis; each
    fits its own normalisation) and key.

    **Arguments:** `kind`; `game`; `train_sets` stacked (`stack_sets`) or `None` (identity
    normalisation); `keys (R,)`; `width`, `depth`.

    **Returns:** the stacked models (leading `R` on every array leaf).
    """
    models = _build_many(model_class(kind), game_constants(game), keys, width, depth)
    return models if train_sets is None else _fit_many(models, train_sets)


def stack_models(models) -> AbstractPolicyModel:
    """Models of one kind and shape stacked along a new leading axis."""
    models = list(models)
    if not models:
        raise ValueError("stack_models: need at least one model")
    if len({type(m) for m in models}) > 1:
        raise ValueError("stack_models: the models are of different kinds")
    arrays = [eqx.filter(m, eqx.is_array) for m in models]
    static = eqx.filter(models[0], eqx.is_array, inverse=True)
    return eqx.combine(jax.tree.map(lambda *a: jnp.stack(a), *arrays), static)


def model_count(models: AbstractPolicyModel) -> int | None:
    """The leading axis of stacked models, or `None` for one unstacked model."""
    offset = models.input_norm.offset
    return None if offset.ndim == 1 else int(offset.shape[0])


def unstack_models(models: AbstractPolicyModel) -> list[AbstractPolicyModel]:
    """The list of models of a stack."""
    M = model_count(models)
    if M is None:
        return [models]
    arrays, static = eqx.partition(models, eqx.is_array)
    return [eqx.combine(jax.tree.map(lambda a: a[i], arrays), static) for i in range(M)]


def trainable_filter(model: AbstractPolicyModel):
    """The filter spec of the trained arrays: every inexact array except normalisation."""
    return jax.tree.map(
        lambda node: False if isinstance(node, Normalisation) else eqx.is_inexact_array(node),
        model,
        is_leaf=lambda node: isinstance(node, Normalisation),
    )
