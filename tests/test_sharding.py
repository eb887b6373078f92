"""`nash_jax.solve` over several local devices (`jax.sharding`, docs/SOLVER.md) and the
shard assignment of a multi-process `generate_dataset`.

The sharded solve runs in a subprocess whose CPU is split into two XLA host devices
(`XLA_FLAGS=--xla_force_host_platform_device_count=2`; nash_jax appends its own flag at
import), while this process solves the same states on its single device. Small solver
options keep the two compilations short.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import nash_jax
from nash_jax import _solve
from nash_jax.data import shard_owner

ROOT = Path(__file__).resolve().parents[1]
STATES = np.array([(15.0, 25.0, 20.0, 18.0), (19.5, 23.5, 15.5, 18.5), (16.14, 18.98, 17.1, 18.17)])
T0 = np.array([0.0, 0.5, 0.0])  # one state played from t0 = 0.5
BATCH = 3  # lanes per round; on two devices rounded up to 4 (two per device)
OPTIONS = dict(num_segments=4, steps_per_segment=5, max_iterations=20, backtracking=(1.0, 0.5))

SCRIPT = """
import json, sys
import jax, numpy as np
import nash_jax
from nash_jax import _solve

devices = []
real = _solve._newton_round
def spy(*args):
    out = real(*args)
    devices.append(len(jax.tree.leaves(out)[0].sharding.device_set))
    return out
_solve._newton_round = spy
spec = json.loads(sys.argv[1])
eq = nash_jax.solve(
    nash_jax.intersection(), np.asarray(spec["x0"]), np.asarray(spec["t0"]),
    options=nash_jax.SolverOptions(**spec["options"]), batch_size=spec["batch"],
)
np.savez(sys.argv[2], **{k: np.asarray(getattr(eq, k)) for k in eq.__dataclass_fields__})
mesh = _solve.lane_mesh()
print(json.dumps({"local_devices": len(jax.local_devices()), "mesh": None if mesh is None else mesh.size,
                  "round_devices": sorted(set(devices))}))
"""


def test_two_devices_give_the_one_device_results(tmp_path) -> None:
    """Each lane's arithmetic is the same on either device; only the vectorised width of
    a batch changes (2 lanes per device against 3 on one), which moves roundoff: the
    returned equilibria agree to the tolerance of `tests/test_solve.py::
    test_batch_size_does_not_change_results` (measured: 3e-12 absolute on values ~1e3).
    A guess that did not converge is compared by its flags and iteration count only: its
    final residual is wherever a failing Newton iteration stopped, which amplifies the
    roundoff (measured: 2e-3 on a residual of 258)."""
    options = {**OPTIONS, "backtracking": list(OPTIONS["backtracking"])}
    spec = json.dumps({"x0": STATES.tolist(), "t0": T0.tolist(), "options": options, "batch": BATCH})
    out = tmp_path / "two.npz"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    child = subprocess.Popen(
        [sys.executable, "-c", SCRIPT, spec, str(out)], cwd=ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        with jax.default_device(jax.devices("cpu")[0]):
            one = jax.tree.map(
                np.asarray,
                nash_jax.solve(nash_jax.intersection(), STATES, T0,
                               options=nash_jax.SolverOptions(**OPTIONS), batch_size=BATCH),
            )  # fmt: skip
        stdout, stderr = child.communicate(timeout=600)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 0, stderr[-3000:]
    report = json.loads(stdout.strip().splitlines()[-1])
    assert report == {"local_devices": 2, "mesh": 2, "round_devices": [2]}, report
    assert one.converged.all()
    with np.load(out) as two:
        np.testing.assert_array_equal(two["guess_converged"], one.guess_converged)
        for name in one.__dataclass_fields__:
            a, b = getattr(one, name), two[name]
            assert a.shape == b.shape and a.dtype == b.dtype, name
            if name == "guess_residual":
                a, b = a[one.guess_converged], b[one.guess_converged]
            if a.dtype == np.float64:
                np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-11, err_msg=name)
            else:
                np.testing.assert_array_equal(b, a, err_msg=name)


def test_one_device_is_not_sharded() -> None:
    if len(jax.local_devices()) != 1:
        pytest.skip("this process has several local devices")
    assert _solve.lane_mesh() is None
    assert _solve._round_up(7, None) == 7


def test_lane_counts_round_up_to_the_device_count() -> None:
    mesh = _solve.lane_mesh()
    if mesh is None:  # build a 2-device mesh shape without devices: only `size` is used

        class Two:
            size = 2

        mesh = Two()
    n = mesh.size
    assert [_solve._round_up(k, mesh) for k in (1, n, n + 1)] == [n, n, 2 * n]


def test_shard_owner_assigns_round_robin() -> None:
    owners = [shard_owner(j, 3) for j in range(7)]
    assert owners == [0, 1, 2, 0, 1, 2, 0]
    assert {shard_owner(j, 1) for j in range(5)} == {0}
    with pytest.raises(ValueError, match="process_count"):
        shard_owner(0, 0)
    with pytest.raises(ValueError, match="index"):
        shard_owner(-1, 2)
