"""XLA:CPU flags nash_jax sets before JAX starts its backend (see the package docstring)."""

import os
import warnings

_FLAG = "--xla_cpu_experimental_ynn_fusion_type="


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
            "fusion stays on and the solver runs several times slower on CPU. Import "
            "nash_jax first, or set XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=",
            stacklevel=3,
        )
        return
    os.environ["XLA_FLAGS"] = (flags + " " + _FLAG).strip()
