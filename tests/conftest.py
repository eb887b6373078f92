"""Shared test configuration: float64 JAX and a PRNG key.

`nash_jax` is imported first, before anything starts JAX's CPU backend, so that its XLA
flags (see the package docstring) take effect. x64 is switched on at import time, before any
test module builds an array, so that every array in the suite is float64 (the package would
switch it on lazily inside `nash_jax.intersection` / `nash_jax.solve`, which would leave
arrays made earlier in float32).
"""

import os

os.environ["NASH_JAX_COMPILATION_CACHE"] = "off"  # `cli.main` in tests: no cache in the user's home

import nash_jax  # first: sets XLA flags before the backend starts

import jax
import pytest

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def game() -> nash_jax.IntersectionGame:
    """The paper's intersection game with SPEC.md's values (test modules that need other
    parameters define their own `game`)."""
    return nash_jax.intersection()


@pytest.fixture
def key() -> jax.Array:
    """A fixed PRNG key; tests split it for their random draws."""
    return jax.random.PRNGKey(20240613)
