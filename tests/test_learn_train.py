"""Training sets, full-batch training with the paper's early stopping, vmapped runs
(`nash_jax.learn`, docs/LEARNING.md)."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_learn_models import TIMES, _arrays, synthetic_split

import nash_jax
from nash_jax import learn
from nash_jax.learn._normalisation import identity


@pytest.fixture(scope="module")
def split(game):
    return synthetic_split(game, 12, seed=0, late=2)


@pytest.fixture(scope="module")
def validation(game):
    return learn.training_set(synthetic_split(game, 6, seed=1), game, TIMES, trajectories=True)


# ---------------------------------------------------------------------------------------
# Training sets
# ---------------------------------------------------------------------------------------


def test_training_set_keeps_the_valid_samples_with_restricted_structure(game, split) -> None:
    s = learn.training_set(split, game, TIMES, indices=[0, 10, 11], capacity=100, trajectories=True)
    n_late = int(np.sum(TIMES >= 0.5 - 1e-9))
    assert s.size == 100 and float(s.count()) == 31 + 2 * n_late
    w = np.asarray(s.weight)
    assert np.all(w[: 31 + 2 * n_late] == 1) and np.all(w[31 + 2 * n_late :] == 0)
    real = w > 0
    t = np.asarray(s.t)[real]
    assert np.all(t[31:] >= 0.5 - 1e-6)  # the late trajectories' samples before t0 are dropped
    y = np.asarray(s.structure)[real]
    assert np.all(y[..., 1] >= t[:, None] - 1e-6)  # t_in restricted to [t, T]
    ended = y[..., 2] <= t[:, None] - 1e-6
    assert not np.any(ended & (y[..., 3] != 0))  # a step that has ended is no interaction
    np.testing.assert_allclose(np.asarray(s.x)[:31], split["grid_states"][0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(s.values)[:31], split["grid_values"][0], rtol=1e-6)
    traj = np.asarray(s.trajectory)
    assert traj.shape == (100, 31, 2)
    np.testing.assert_allclose(traj[5, 5:, 1], split["grid_costates"][0, 5:, 1, 3], rtol=1e-6)
    assert np.all(traj[5, :5] == 0) and np.all(traj[~real] == 0)
    assert np.all(np.isfinite(np.asarray(s.x)))


def test_concatenate_pad_and_stack(game, split) -> None:
    a = learn.training_set(split, game, TIMES, indices=[0, 1])
    b = learn.training_set(split, game, TIMES, indices=[2])
    c = learn.concatenate_sets(a, b, capacity=120)
    assert c.size == 120 and float(c.count()) == 93
    np.testing.assert_array_equal(np.asarray(c.x)[62:93], np.asarray(b.x))
    stacked = learn.stack_sets([learn.pad_set(a, 120), c])
    assert stacked.x.shape == (2, 120, 4) and stacked.weight.shape == (2, 120)
    with pytest.raises(ValueError, match="different sizes"):
        learn.stack_sets([a, b])
    with pytest.raises(ValueError, match="capacity"):
        learn.pad_set(a, 10)
    with pytest.raises(ValueError, match="capacity"):
        learn.training_set(split, game, TIMES, capacity=5)
    with pytest.raises(ValueError, match="indices"):
        learn.training_set(split, game, TIMES, indices=[99])
    with pytest.raises(ValueError, match="times"):
        learn.training_set(split, game, TIMES[:-1])
    with pytest.raises(ValueError, match="trajectory"):
        learn.concatenate_sets(a, learn.training_set(split, game, TIMES, indices=[3], trajectories=True))


# ---------------------------------------------------------------------------------------
# Early stopping on crafted validation curves
# ---------------------------------------------------------------------------------------


class _Scalar(learn.AbstractPolicyModel):
    """One parameter `p`; the loss `-p` makes Adam step `p` up by the learning rate every
    epoch, so the validation error `curve(p)` is a crafted function of the epoch."""

    kind: ClassVar[str] = "scalar"
    p: jax.Array
    input_norm: object
    zigzag: jax.Array  # int 0/1: which curve (an array, so that both kinds stack)
    player_states: tuple = eqx.field(static=True, default=((0, 1), (2, 3)))

    def costate(self, x, t):
        return jnp.zeros((2, 4))

    def training_loss(self, data, trajectory_weight, targets=None):
        return -self.p + 0.0 * jnp.sum(data.weight)

    def validation_error(self, data):
        valley = (self.p - 1.0) ** 2  # falls until p = 1 (epoch 100), rises after
        zigzag = -self.p + 0.01 * jnp.cos(jnp.pi * self.p / 0.01)  # rises on even epochs only
        return jnp.where(self.zigzag == 1, zigzag, valley)


def _scalar(curve):
    return _Scalar(p=jnp.zeros((), jnp.float32), input_norm=identity(5),
                   zigzag=jnp.asarray(int(curve == "zigzag"), jnp.int32))  # fmt: skip


def test_early_stop_after_accumulated_rises_keeps_the_best(game, split, validation) -> None:
    s = learn.training_set(split, game, TIMES, indices=[0])
    model, h = learn.train(_scalar("valley"), s, validation, learn.TrainOptions(max_epochs=1000, patience=50,
                                                                                 chunk_epochs=64))  # fmt: skip
    assert bool(h.stopped_early) and int(h.rises) == 50
    assert int(h.epochs) == 150  # rises from epoch 101 on
    assert int(h.best_epoch) == 100 and abs(float(model.p) - 1.0) < 1e-3
    curve = np.asarray(h.validation)
    assert np.all(np.isfinite(curve[:150])) and np.all(np.isnan(curve[150:]))
    np.testing.assert_allclose(float(h.best_validation), np.nanmin(curve), rtol=1e-6)

    model, h = learn.train(_scalar("zigzag"), s, validation, learn.TrainOptions(max_epochs=1000, patience=10,
                                                                                 chunk_epochs=64))  # fmt: skip
    assert int(h.epochs) == 20 and int(h.rises) == 10  # rises on epochs 2, 4, ..., 20
    assert int(h.best_epoch) == 19

    model, h = learn.train(_scalar("valley"), s, validation, learn.TrainOptions(max_epochs=120, patience=50,
                                                                                 chunk_epochs=64))  # fmt: skip
    assert int(h.epochs) == 120 and not bool(h.stopped_early) and int(h.rises) == 20


def test_finished_runs_freeze_while_others_go_on(game, split, validation) -> None:
    s = learn.training_set(split, game, TIMES, indices=[0])
    models = learn.stack_models([_scalar("zigzag"), _scalar("valley")])
    out, h = learn.train_many(models, learn.stack_sets([s, s]), validation,
                              learn.TrainOptions(max_epochs=1000, patience=10, chunk_epochs=64))  # fmt: skip
    np.testing.assert_array_equal(h.epochs, [20, 110])
    np.testing.assert_array_equal(h.best_epoch, [19, 100])


@pytest.mark.parametrize("shrink", [True, False])
def test_stopped_runs_leave_the_batch(game, split, validation, monkeypatch, shrink) -> None:
    # five runs; the three zigzag ones stop at epoch 20, then (shrink_batch) only the two valley ones train
    from nash_jax.learn import _train

    batches = []
    chunk = _train._chunk_many
    monkeypatch.setattr(_train, "_chunk_many", lambda state, *a: batches.append(state.done.shape[0]) or chunk(state, *a))
    s = learn.training_set(split, game, TIMES, indices=[0])
    curves = ["valley", "zigzag", "valley", "zigzag", "zigzag"]
    seen = []
    out, h = learn.train_many(learn.stack_models([_scalar(c) for c in curves]), learn.stack_sets([s] * 5), validation,
                              learn.TrainOptions(max_epochs=1000, patience=10, chunk_epochs=16, shrink_batch=shrink),
                              progress=lambda *a: seen.append(a))  # fmt: skip
    assert batches == [5, 5] + [2 if shrink else 5] * 5  # epochs 1-32 all five, 33-112 the two valley runs
    assert all(a[4].shape == (5,) for a in seen) and list(seen[1][4]) == [False, True, False, True, True]
    np.testing.assert_array_equal(h.epochs, [110, 20, 110, 20, 20])
    np.testing.assert_array_equal(h.best_epoch, [100, 19, 100, 19, 19])
    np.testing.assert_allclose(np.asarray(out.p), [1.0, 0.19, 1.0, 0.19, 0.19], atol=1e-3)
    curve = np.asarray(h.validation)
    assert np.all(np.isfinite(curve[[0, 2], :110])) and np.all(np.isnan(curve[[0, 2], 110:]))
    assert np.all(np.isfinite(curve[[1, 3, 4], :20])) and np.all(np.isnan(curve[[1, 3, 4], 20:]))


class _Killed(Exception):
    """Stands for a kill between two chunks."""


@pytest.mark.parametrize("shrink", [True, False])
def test_a_killed_training_resumes_to_the_uninterrupted_result(game, split, validation, tmp_path, shrink) -> None:
    s = learn.training_set(split, game, TIMES, indices=[0])
    curves = ["valley", "zigzag", "valley", "zigzag", "zigzag"]
    args = (learn.stack_models([_scalar(c) for c in curves]), learn.stack_sets([s] * 5), validation,
            learn.TrainOptions(max_epochs=1000, patience=10, chunk_epochs=16, shrink_batch=shrink))  # fmt: skip
    out, h = learn.train_many(*args)
    path = tmp_path / "progress.eqx"
    for kill_after in (1, 3):  # before the zigzag runs stop (epoch 20), and after (shrunk batch)
        path.unlink(missing_ok=True)
        chunks = []

        def kill(*a):
            chunks.append(a[0])
            if len(chunks) == kill_after:
                raise _Killed

        with pytest.raises(_Killed):
            learn.train_many(*args, progress=kill, checkpoint=path, checkpoint_seconds=0.0)
        seen = []
        again, h2 = learn.train_many(*args, progress=lambda *a: seen.append(a[0]), checkpoint=path)
        assert seen[0] == chunks[-1] + 16  # went on from the last chunk before the kill
        np.testing.assert_array_equal(np.asarray(again.p), np.asarray(out.p))
        for a, b in zip(jax.tree.leaves(h2), jax.tree.leaves(h)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # the finished state is on disk: a rerun returns it without training
    seen = []
    done, _ = learn.train_many(*args, progress=lambda *a: seen.append(a), checkpoint=path)
    assert seen == [] and np.array_equal(np.asarray(done.p), np.asarray(out.p))


def test_a_checkpoint_of_another_training_is_refused(game, split, validation, tmp_path) -> None:
    s = learn.training_set(split, game, TIMES, indices=[0])
    opts = learn.TrainOptions(max_epochs=32, patience=10, chunk_epochs=16)
    path = tmp_path / "progress.eqx"
    learn.train_many(learn.stack_models([_scalar("valley")]), learn.stack_sets([s]), validation, opts,
                     checkpoint=path)  # fmt: skip
    other = learn.TrainOptions(max_epochs=32, patience=10, chunk_epochs=16, learning_rate=0.02)
    with pytest.raises(ValueError, match="another training"):
        learn.train_many(learn.stack_models([_scalar("valley")]), learn.stack_sets([s]), validation, other,
                         checkpoint=path)  # fmt: skip
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable training checkpoint"):
        learn.train_many(learn.stack_models([_scalar("valley")]), learn.stack_sets([s]), validation, opts,
                         checkpoint=path)  # fmt: skip


# ---------------------------------------------------------------------------------------
# Real models
# ---------------------------------------------------------------------------------------

OPTS = learn.TrainOptions(max_epochs=40, patience=1000, chunk_epochs=20)


def test_vmapped_runs_equal_sequential_runs_and_learn(game, split, validation) -> None:
    # the co-state network (the value network trains through the same loop in test_learn_cli)
    kind = "costate"
    rng = np.random.default_rng(0)
    sets = [learn.pad_set(learn.training_set(split, game, TIMES, indices=np.sort(rng.choice(12, 8, replace=False))),
                          8 * 31) for _ in range(2)]  # fmt: skip
    keys = jax.random.split(jax.random.key(4), 2)
    stacked = learn.stack_sets(sets)
    models = learn.make_models(kind, game, stacked, keys)
    seen = []
    out, h = learn.train_many(models, stacked, validation, OPTS, progress=lambda *a: seen.append(a))
    assert [a[0] for a in seen] == [20, 40]
    assert np.all(np.asarray(h.epochs) == 40)
    for r, (m0, s) in enumerate(zip(learn.unstack_models(models), sets)):
        m1, h1 = learn.train(m0, s, validation, OPTS)
        np.testing.assert_allclose(h1.validation, h.validation[r], rtol=1e-4)
        np.testing.assert_allclose(h1.train_loss, h.train_loss[r], rtol=1e-4)
        for a, b in zip(_arrays(m1), _arrays(learn.unstack_models(out)[r])):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        # the full-batch steps fit the training set
        assert float(h1.train_loss[-1]) < 0.5 * float(h1.train_loss[0])
    # warm start continues from the trained parameters
    again, h2 = learn.train_many(out, stacked, validation, OPTS)
    assert np.all(np.asarray(h2.best_validation) <= np.asarray(h.best_validation) * (1 + 1e-6))


@pytest.mark.parametrize("kind", ["costate", "value"])
def test_runs_stopping_at_different_epochs_equal_sequential_runs(game, split, validation, kind) -> None:
    # three runs stop in three different chunks, so the batch shrinks 3 -> 2 -> 1 on the way
    rng = np.random.default_rng(0)
    sets = [learn.pad_set(learn.training_set(split, game, TIMES, indices=np.sort(rng.choice(12, 8, replace=False))),
                          8 * 31) for _ in range(3)]  # fmt: skip
    models = learn.make_models(kind, game, learn.stack_sets(sets), jax.random.split(jax.random.key(4), 3))
    opts = learn.TrainOptions(max_epochs=200, patience=15, chunk_epochs=5, shrink_batch=True)
    out, h = learn.train_many(models, learn.stack_sets(sets), validation, opts)
    assert len(set((np.asarray(h.epochs) - 1) // 5)) == 3 and bool(np.all(h.stopped_early))
    for r, (m0, s) in enumerate(zip(learn.unstack_models(models), sets)):
        m1, h1 = learn.train(m0, s, validation, opts)
        assert int(h1.epochs) == int(h.epochs[r]) and int(h1.best_epoch) == int(h.best_epoch[r])
        np.testing.assert_allclose(h1.validation, h.validation[r], rtol=1e-4)
        for a, b in zip(_arrays(m1), _arrays(learn.unstack_models(out)[r])):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_bad_training_input_raises(game, split, validation) -> None:
    s = learn.training_set(split, game, TIMES, indices=[0])
    m = learn.make_model("value", game, s, jax.random.key(0))
    with pytest.raises(ValueError, match="stacked"):
        learn.train_many(m, s, validation)
    with pytest.raises(ValueError, match="unstacked"):
        learn.train(learn.stack_models([m]), s, validation)
    with pytest.raises(ValueError, match="max_epochs"):
        learn.TrainOptions(max_epochs=0)
    with pytest.raises(ValueError, match="learning_rate"):
        learn.TrainOptions(learning_rate=-1.0)
    with pytest.raises(ValueError, match="shrink_batch"):
        learn.TrainOptions(shrink_batch=1)
    with pytest.raises(ValueError, match="at least one sample"):
        learn.train(m, learn.pad_set(learn.training_set(split, game, TIMES, indices=[]), 31), validation)
