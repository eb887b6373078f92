"""JAX's persistent compilation cache, turned on by `nash_jax.enable_compilation_cache`
(and by the command line), never by `import nash_jax`. The processes that compile run
as subprocesses: the cache setting is global to a process and read once."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import nash_jax
from nash_jax._solver import _compilation_cache

SCRIPT = """
import sys
import nash_jax, jax, jax.numpy as jnp
print("DIR", nash_jax.enable_compilation_cache(min_compile_seconds=0.0))
jax.jit(lambda x: jnp.sin(x) * jnp.cos(x) + x ** 3)(jnp.ones(7)).block_until_ready()
"""


def _run(env: dict) -> str:
    done = subprocess.run([sys.executable, "-c", SCRIPT], env={**os.environ, **env},
                          capture_output=True, text=True, timeout=300, check=True)  # fmt: skip
    return next(line[4:] for line in done.stdout.splitlines() if line.startswith("DIR "))


def test_the_cache_stores_compiled_programs_where_asked_and_can_be_turned_off(tmp_path) -> None:
    cache = tmp_path / "cache"
    assert _run({_compilation_cache.ENV: str(cache)}) == str(cache)
    entries = sorted(p.name for p in cache.rglob("*") if p.is_file())
    assert entries  # the program was written
    assert _run({_compilation_cache.ENV: str(cache)}) == str(cache)
    assert sorted(p.name for p in cache.rglob("*") if p.is_file()) == entries  # read, not added
    assert _run({_compilation_cache.ENV: "off", "XDG_CACHE_HOME": str(tmp_path / "xdg")}) == "None"
    assert not (tmp_path / "xdg").exists()


def test_default_directory_and_import_leave_jax_alone(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv(_compilation_cache.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert _compilation_cache.default_cache_dir() == tmp_path / "nash_jax" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert _compilation_cache.default_cache_dir() == Path.home() / ".cache" / "nash_jax" / "jax"
    for off in ("off", "0", "", "None"):
        monkeypatch.setenv(_compilation_cache.ENV, off)
        assert _compilation_cache.default_cache_dir() is None
        assert nash_jax.enable_compilation_cache() is None
    # importing nash_jax sets nothing (in a fresh process: the tests' own cache is on here)
    done = subprocess.run(
        [sys.executable, "-c", "import nash_jax, jax; print(jax.config.jax_compilation_cache_dir)"],
        env={k: v for k, v in os.environ.items() if k != _compilation_cache.ENV},
        capture_output=True, text=True, timeout=300, check=True,
    )  # fmt: skip
    assert done.stdout.strip() == "None"


def test_an_uncreatable_directory_warns_and_compiles_without_cache(tmp_path) -> None:
    import warnings

    blocked = tmp_path / "a-file"
    blocked.write_text("x")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert nash_jax.enable_compilation_cache(blocked / "cache") is None
    assert any("no compilation cache" in str(w.message) for w in caught)
