"""Affine normalisation stored inside a model: `z = (a - offset) / scale`, `a = offset + scale z`.

Fitted from weight-masked samples with `jnp` operations only, so a stack of models with
different training subsets can fit theirs under `vmap`. The arrays are data of the model,
never trained (`_models.trainable_filter` leaves them out).
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

DTYPE = jnp.float32
"""The dtype of every model array (and of the training sets)."""

_MIN_SCALE = 1e-6


class Normalisation(eqx.Module):
    """`normalise(a) = (a - offset) / scale` per feature (last axis)."""

    offset: Float[Array, " features"]
    scale: Float[Array, " features"]

    def normalise(self, a: Float[Array, "... features"]) -> Float[Array, "... features"]:
        offset, scale = jax.lax.stop_gradient((self.offset, self.scale))
        return (a - offset) / scale

    def denormalise(self, z: Float[Array, "... features"]) -> Float[Array, "... features"]:
        offset, scale = jax.lax.stop_gradient((self.offset, self.scale))
        return offset + scale * z


def identity(features: int) -> Normalisation:
    """The identity normalisation of `features` features."""
    return Normalisation(jnp.zeros(features, DTYPE), jnp.ones(features, DTYPE))


def _weights(a, weight):
    w = jnp.asarray(weight, DTYPE).reshape(-1)
    return a.reshape(w.shape[0], -1), w


def standardise(a: Float[Array, "samples features"], weight: Float[Array, " samples"]) -> Normalisation:
    """Mean and standard deviation over the samples with `weight > 0` (a zero or tiny
    standard deviation becomes 1, so constant features pass through shifted)."""
    a = jnp.asarray(a, DTYPE)
    a2, w = _weights(a, weight)
    total = jnp.maximum(jnp.sum(w), 1.0)
    mean = jnp.sum(w[:, None] * a2, axis=0) / total
    var = jnp.sum(w[:, None] * (a2 - mean) ** 2, axis=0) / total
    std = jnp.sqrt(var)
    std = jnp.where(std > _MIN_SCALE * jnp.maximum(1.0, jnp.abs(mean)), std, 1.0)
    return Normalisation(mean.astype(DTYPE), std.astype(DTYPE))


def min_max(
    a: Float[Array, "samples features"], weight: Float[Array, " samples"], reach: float = 0.9
) -> Normalisation:
    """Maps `[min, max]` of the weighted samples onto `[-reach, reach]` (inside the range of
    a `tanh` output layer)."""
    a = jnp.asarray(a, DTYPE)
    a2, w = _weights(a, weight)
    on = w[:, None] > 0
    lo = jnp.min(jnp.where(on, a2, jnp.inf), axis=0)
    hi = jnp.max(jnp.where(on, a2, -jnp.inf), axis=0)
    empty = ~jnp.isfinite(lo)
    lo, hi = jnp.where(empty, -1.0, lo), jnp.where(empty, 1.0, hi)
    half = 0.5 * (hi - lo) / reach
    half = jnp.where(half > _MIN_SCALE * jnp.maximum(1.0, jnp.abs(hi)), half, 1.0)
    return Normalisation((0.5 * (hi + lo)).astype(DTYPE), half.astype(DTYPE))
