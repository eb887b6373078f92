"""JAX's persistent compilation cache for nash_jax's programs, set up on request.

Every process compiles `solve`'s programs afresh; with the cache on, the first process
writes each compiled program to disk and the later ones load it (keyed by the program,
the JAX/jaxlib versions, the backend and the XLA flags, so a changed program or flag
compiles anew). Importing nash_jax never turns it on: `enable_compilation_cache` does,
and the `nash-jax` command line calls it first thing (docs/SOLVER.md, "Compilation").
"""

import os
import warnings
from pathlib import Path

ENV = "NASH_JAX_COMPILATION_CACHE"
"""Environment variable: the cache directory, or `off` (also `0`, `false`, `none`, empty)
for no cache."""

_OFF = ("", "0", "off", "false", "none", "no")


def default_cache_dir() -> Path | None:
    """`$NASH_JAX_COMPILATION_CACHE` (`None` where it says `off`), else
    `$XDG_CACHE_HOME/nash_jax/jax`, else `~/.cache/nash_jax/jax`."""
    value = os.environ.get(ENV)
    if value is not None:
        return None if value.strip().lower() in _OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "nash_jax" / "jax"


def enable_compilation_cache(
    path: str | os.PathLike | None = None, *, min_compile_seconds: float = 1.0
) -> Path | None:
    """Turn on JAX's persistent compilation cache (`jax_compilation_cache_dir`) for the
    programs compiled from now on in this process.

    Call it before the first compilation (JAX reads the setting once). The cache is
    trusted: whoever can write to the directory can make this process run code, so do
    not point it at a directory others may write to (JAX's documentation, "Persistent
    compilation cache").

    **Arguments:**
    - `path`: the cache directory (created); default `default_cache_dir()`.
    - `min_compile_seconds`: programs that compile faster are not stored (JAX's
      `jax_persistent_cache_min_compile_time_secs`).

    **Returns:** the directory in use, or `None` where the cache is off
    (`$NASH_JAX_COMPILATION_CACHE=off`) or the directory cannot be created (a warning
    says why; compiling goes on without the cache).
    """
    import jax

    directory = default_cache_dir() if path is None else Path(path)
    if directory is None:
        return None
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        warnings.warn(f"nash_jax: no compilation cache: cannot create {directory} ({e})", stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
    return directory
