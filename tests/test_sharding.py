"""`nash_jax.solve` over several local devices (`jax.sharding`, docs/SOLVER.md) and the
shard assignment of a multi-process `generate_dataset`.

The solves run in two subprocesses, one whose CPU is one device and one whose CPU is split
into two (`NASH_JAX_CPU_DEVICES`, which nash_jax reads at import). Small solver options
keep the two compilations short.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import nash_jax  # noqa: F401  (sets up the CPU devices before anything starts JAX)
from nash_jax._solver import _solve
from nash_jax._solver._cpu_backend import cpu_device_count
from nash_jax._solver._devices import device_mesh, map_over_devices
from nash_jax.data import shard_owner

ROOT = Path(__file__).resolve().parents[1]
STATES = np.array([(15.0, 25.0, 20.0, 18.0), (19.5, 23.5, 15.5, 18.5), (16.14, 18.98, 17.1, 18.17)])
T0 = np.array([0.0, 0.5, 0.0])  # one state played from t0 = 0.5
BATCH = 3  # lanes per round; on two devices rounded up to 4 (two per device)
# discretisation_rtol None: on this coarse grid every state would be refined twice (to 10
# and 20 steps), compiling each program twice more per process for the same functions on
# finer grids (tests/test_grid_refinement.py tests the refinement)
OPTIONS = dict(num_segments=4, steps_per_segment=5, max_iterations=20, backtracking=(1.0, 0.5),
               discretisation_rtol=None)  # fmt: skip

SCRIPT = """
import json, sys
import jax, numpy as np
import nash_jax
from nash_jax._solver import _solve
from nash_jax._solver._devices import device_mesh

devices = []
real = _solve._newton_round
def spy(*args, **kwargs):
    out = real(*args, **kwargs)
    devices.append(len(jax.tree.leaves(out)[0].sharding.device_set))
    return out
_solve._newton_round = spy
spec = json.loads(sys.argv[1])
eq = nash_jax.solve(
    nash_jax.intersection(), np.asarray(spec["x0"]), np.asarray(spec["t0"]),
    options=nash_jax.SolverOptions(**spec["options"]), batch_size=spec["batch"],
)
np.savez(sys.argv[2], **{k: np.asarray(getattr(eq, k)) for k in eq.__dataclass_fields__})
mesh = device_mesh()
print(json.dumps({"local_devices": len(jax.local_devices()), "mesh": None if mesh is None else mesh.size,
                  "round_devices": sorted(set(devices))}))
"""


def _solve_in_child(devices: int, spec: str, out: Path) -> subprocess.Popen:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "NASH_JAX_CPU_DEVICES": str(devices)}
    return subprocess.Popen(
        [sys.executable, "-c", SCRIPT, spec, str(out)], cwd=ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def test_two_devices_give_the_one_device_results(tmp_path) -> None:
    """Each lane's arithmetic is the same on either device; only the vectorised width of
    a batch changes (2 lanes per device against 3 on one), which moves roundoff: the
    returned equilibria agree to the tolerance of `tests/test_solve.py::
    test_batch_size_does_not_change_results` (measured: 3e-12 absolute on values ~1e3).
    A guess that did not converge is compared by its flags and iteration count only: its
    final residual is wherever a failing Newton iteration stopped, which amplifies the
    roundoff (measured: 2e-3 on a residual of 258). One process per device count
    (`NASH_JAX_CPU_DEVICES`, read at import): one device is not sharded at all."""
    options = {**OPTIONS, "backtracking": list(OPTIONS["backtracking"])}
    spec = json.dumps({"x0": STATES.tolist(), "t0": T0.tolist(), "options": options, "batch": BATCH})
    children = {n: _solve_in_child(n, spec, tmp_path / f"{n}.npz") for n in (1, 2)}
    reports = {}
    try:
        for n, child in children.items():
            stdout, stderr = child.communicate(timeout=600)
            assert child.returncode == 0, stderr[-3000:]
            reports[n] = json.loads(stdout.strip().splitlines()[-1])
    finally:
        for child in children.values():
            if child.poll() is None:
                child.kill()
    assert reports[1] == {"local_devices": 1, "mesh": None, "round_devices": [1]}, reports
    assert reports[2] == {"local_devices": 2, "mesh": 2, "round_devices": [2]}, reports
    with np.load(tmp_path / "1.npz") as one, np.load(tmp_path / "2.npz") as two:
        assert one["converged"].all()
        np.testing.assert_array_equal(two["guess_converged"], one["guess_converged"])
        for name in one.files:
            a, b = one[name], two[name]
            assert a.shape == b.shape and a.dtype == b.dtype, name
            if name == "guess_residual":
                a, b = a[one["guess_converged"]], b[one["guess_converged"]]
            if a.dtype == np.float64:
                np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-11, err_msg=name)
            else:
                np.testing.assert_array_equal(b, a, err_msg=name)


def test_cpu_device_count_is_one_per_core_unless_chosen() -> None:
    assert cpu_device_count({}, usable_cores=2) == 2
    assert cpu_device_count({}, usable_cores=1) == 1
    assert cpu_device_count({"NASH_JAX_CPU_DEVICES": "3"}, usable_cores=2) == 3
    # a count the user gave XLA is left alone
    flags = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    assert cpu_device_count(flags, usable_cores=2) is None
    for bad in ("0", "-1", "two", ""):
        with pytest.raises(ValueError, match="NASH_JAX_CPU_DEVICES"):
            cpu_device_count({"NASH_JAX_CPU_DEVICES": bad}, usable_cores=2)


def test_this_process_has_one_cpu_device_per_usable_core() -> None:
    """The test modules import nash_jax before anything starts JAX's backend, so nash_jax's
    default applies in this process unless the environment chose a count."""
    expected = cpu_device_count()
    if expected is None:
        pytest.skip("XLA_FLAGS chose the CPU device count")
    assert len(jax.devices("cpu")) == expected
    mesh = device_mesh()
    assert (mesh is None) == (expected == 1)


def test_lane_counts_round_up_to_the_device_count() -> None:
    assert _solve._round_up(7, None) == 7

    class Two:  # a 2-device mesh's shape without devices: only `size` is used
        size = 2

    assert [_solve._round_up(k, Two()) for k in (1, 2, 3)] == [2, 2, 4]


def test_shard_owner_assigns_round_robin() -> None:
    owners = [shard_owner(j, 3) for j in range(7)]
    assert owners == [0, 1, 2, 0, 1, 2, 0]
    assert {shard_owner(j, 1) for j in range(5)} == {0}
    with pytest.raises(ValueError, match="process_count"):
        shard_owner(0, 0)
    with pytest.raises(ValueError, match="index"):
        shard_owner(-1, 2)


def test_map_over_devices_equals_vmap_and_pads_to_whole_blocks() -> None:
    mesh = device_mesh()
    if mesh is None:
        pytest.skip("one local device: nothing to split")
    n = mesh.size
    shared = np.array([1.0, -2.0, 0.5])

    def fn(item, w):
        return item["a"] @ w + item["k"]

    for size in (2 * n, 2 * n + 1):  # a whole number of blocks, and one padded
        items = {"a": np.arange(size * 3.0).reshape(size, 3), "k": np.arange(size)}
        out = jax.jit(lambda i, w: map_over_devices(mesh, fn, i, shared=(w,)))(items, shared)
        np.testing.assert_array_equal(out, jax.vmap(fn, (0, None))(items, shared))
        assert out.shape == (size,)
