"""What every benchmark script writes beside its figures (run as `python benchmarks/<name>.py`,
which puts this folder on `sys.path`): the machine, the code measured, and the JSON file,
written atomically (`nash_jax._io.atomic_write`)."""

import datetime
import hashlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np

import nash_jax
from nash_jax._io import atomic_write


def machine() -> dict[str, Any]:
    """The machine and software a benchmark ran on: platform, CPUs (all and usable), load
    average, Python, JAX (version, backend, devices), NumPy, SciPy, nash_jax."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        usable = os.cpu_count()
    try:
        import scipy

        scipy_version = scipy.__version__
    except ImportError:  # pragma: no cover - scipy is in the test extra
        scipy_version = None
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": usable,
        "load_average_1_5_15": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
        "numpy": np.__version__,
        "scipy": scipy_version,
        "nash_jax": nash_jax.__version__,
    }


def source() -> dict[str, Any]:
    """Which code was measured: a hash of the package's source files as they are now, the git
    commit, and whether the package differs from it."""
    root = Path(nash_jax.__file__).resolve().parent
    digest = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        digest.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes())
    out: dict[str, Any] = {"nash_jax_sources_sha256": digest.hexdigest()}
    try:
        git = ["git", "-C", str(root.parent)]
        out["git_commit"] = subprocess.run(git + ["rev-parse", "HEAD"], capture_output=True,
                                           text=True, check=True).stdout.strip()  # fmt: skip
        status = subprocess.run(git + ["status", "--porcelain", "--", "nash_jax"],
                                capture_output=True, text=True, check=True).stdout  # fmt: skip
        out["nash_jax_uncommitted_changes"] = bool(status.strip())
    except (OSError, subprocess.CalledProcessError):
        pass
    return out


def provenance(script: str) -> dict[str, Any]:
    """Taken when a run starts: its command line (`python benchmarks/<script> ARGS`), its
    start time (UTC) and the code measured (`source()`)."""
    return {
        "command": " ".join(["python", f"benchmarks/{script}", *sys.argv[1:]]),
        "started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "source": source(),
    }


def write_json(path: Path, obj: Any, *, allow_nan: bool = True) -> None:
    """Write `obj` as indented JSON to `path` (parent folders created) atomically, and say so."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, (json.dumps(obj, indent=1, allow_nan=allow_nan) + "\n").encode())
    print(f"wrote {path}")
