"""Settings of JAX's CPU backend that nash_jax makes before JAX starts it (see the package
docstring): XLA:CPU's YNNPACK fusion off, and one CPU device per usable core."""

import os
import warnings

import jax

_FLAG = "--xla_cpu_experimental_ynn_fusion_type="
CPU_DEVICES_VARIABLE = "NASH_JAX_CPU_DEVICES"


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge._backends)
    except (ImportError, AttributeError):  # pragma: no cover - private API moved
        return False


def disable_ynn_fusion() -> None:
    """Add `--xla_cpu_experimental_ynn_fusion_type=` to `XLA_FLAGS` unless the user opted
    out (`NASH_JAX_KEEP_XLA_FLAGS=1`) or already set that flag. Warns when the JAX backend
    has already started, since the flag then has no effect."""
    if os.environ.get("NASH_JAX_KEEP_XLA_FLAGS") == "1":
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_experimental_ynn_fusion_type" in flags:
        return
    if _backend_started():
        warnings.warn(
            "nash_jax was imported after JAX started its backend, so XLA:CPU's YNNPACK "
            "fusion stays on and the solver runs several times slower on CPU (and JAX keeps "
            "its CPU device count: one core per device). Import nash_jax first, or set "
            "XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=",
            stacklevel=3,
        )
        return
    os.environ["XLA_FLAGS"] = (flags + " " + _FLAG).strip()


def cpu_device_count(environ=os.environ, usable_cores: int | None = None) -> int | None:
    """How many CPU devices nash_jax asks JAX for: `NASH_JAX_CPU_DEVICES` if set, else one
    per usable core; `None` (leave JAX's choice) when the user already chose, by
    `XLA_FLAGS=--xla_force_host_platform_device_count=...`.

    **Arguments:**
    - `environ`: the environment to read (default `os.environ`).
    - `usable_cores`: the cores this process may run on (default: its CPU affinity).

    **Returns:** a device count >= 1, or `None`.

    **Raises:** `ValueError` when `NASH_JAX_CPU_DEVICES` is not an integer >= 1.
    """
    value = environ.get(CPU_DEVICES_VARIABLE)
    if value is not None:
        try:
            count = int(value)
        except ValueError:
            count = 0
        if count < 1:
            raise ValueError(
                f"{CPU_DEVICES_VARIABLE} must be an integer >= 1 (CPU devices), got {value!r}"
            )
        return count
    if "xla_force_host_platform_device_count" in environ.get("XLA_FLAGS", ""):
        return None
    if usable_cores is None:
        usable_cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, usable_cores or 1)


def split_cpu_into_devices() -> None:
    """One JAX CPU device per usable core (`jax_num_cpu_devices`), so that `solve`, which
    shards its lanes over the local devices, runs on every core: XLA:CPU runs the small
    per-lane arithmetic of one device on one thread. Leaves JAX alone when the user set
    `jax_num_cpu_devices` or the XLA flag, or when the backend has already started;
    `NASH_JAX_CPU_DEVICES=N` chooses the count (`1`: a single device, as plain JAX)."""
    count = cpu_device_count()
    if count is None or jax.config.jax_num_cpu_devices != -1 or _backend_started():
        return
    jax.config.update("jax_num_cpu_devices", count)
