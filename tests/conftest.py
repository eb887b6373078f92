"""Shared test configuration: float64 JAX, a PRNG key, one compilation cache for the run
and the release of compiled programs before the process runs out of memory mappings.

The suite runs on two pytest-xdist workers, a test file per worker at a time
(`-n 2 --dist loadfile` in pyproject.toml), so that a file's module fixtures are built once.

`nash_jax` is imported first, before anything starts JAX's CPU backend, so that its XLA
flags (see the package docstring) take effect. x64 is switched on at import time, before any
test module builds an array, so that every array in the suite is float64 (the package would
switch it on lazily inside `nash_jax.intersection` / `nash_jax.solve`, which would leave
arrays made earlier in float32).
"""

import gc
import os
import shutil
import tempfile

os.environ["NASH_JAX_COMPILATION_CACHE"] = "off"  # `cli.main` in tests: no cache in the user's home

import nash_jax  # first: sets XLA flags before the backend starts

import jax
import pytest

jax.config.update("jax_enable_x64", True)


_CACHE_ENV = "NASH_JAX_TEST_COMPILATION_CACHE"


def pytest_configure(config):
    """One persistent compilation cache for the whole run (JAX's, in a temporary directory
    removed at the end): programs that the tests build afresh but that compile to the same
    program (the same `solve` programs from several test files, and in each pytest-xdist
    worker) are compiled once. The directory is made by the main process and inherited
    by the workers through the environment."""
    if not hasattr(config, "workerinput"):  # the main process (or a run without workers)
        os.environ.setdefault(_CACHE_ENV, tempfile.mkdtemp(prefix="nash_jax-tests-jax-cache-"))
    jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_ENV])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def pytest_unconfigure(config):
    if not hasattr(config, "workerinput"):
        shutil.rmtree(os.environ.pop(_CACHE_ENV, ""), ignore_errors=True)


def _memory_mappings() -> tuple[int, int] | None:
    """This process's memory mappings and Linux's per-process limit (`vm.max_map_count`),
    or None where /proc does not tell."""
    try:
        with open("/proc/self/maps") as f:
            count = sum(1 for _ in f)
        with open("/proc/sys/vm/max_map_count") as f:
            return count, int(f.read())
    except (OSError, ValueError):
        return None


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after a test module once the process holds more than
    half of its memory mappings.

    XLA:CPU keeps every program it compiled loaded (a few memory mappings each) for as long
    as its jitted function's cache holds it; the suite compiles thousands of programs (many
    games, shapes and options) and, kept all, passes Linux's per-process mapping limit
    (`vm.max_map_count`, 65530 by default), where XLA:CPU crashes compiling the next program
    (a segfault or an abort late in the suite). Below that, modules share their programs
    (`solve` for 4 states of the intersection compiles once for several test files).
    """
    yield
    maps = _memory_mappings()
    if maps is not None and maps[0] > maps[1] // 2:
        jax.clear_caches()
        gc.collect()


@pytest.fixture(scope="session")
def game() -> nash_jax.IntersectionGame:
    """The paper's intersection game with SPEC.md's values (test modules that need other
    parameters define their own `game`)."""
    return nash_jax.intersection()


@pytest.fixture
def key() -> jax.Array:
    """A fixed PRNG key; tests split it for their random draws."""
    return jax.random.PRNGKey(20240613)
