"""Full-batch Adam with the paper's early stopping, compiled, for one run or many under
`vmap` (SPEC.md: "Training: full batch, learning rate 0.01; early stop once 500 epochs with
rising validation error have accumulated"; docs/LEARNING.md).

One epoch is one Adam step on the whole (weighted) training set followed by the
validation error of the new parameters. An epoch whose validation error is higher than the
previous epoch's counts as rising; a run stops once `patience` rising epochs have
accumulated (not necessarily consecutive) or after `max_epochs`, and returns the
parameters with the lowest validation error seen (the initial ones count, as epoch 0).

The epochs run inside `lax.scan` in compiled chunks of `chunk_epochs`; between chunks
Python only reports progress and checks which runs have stopped. Runs train together
under `vmap` on one device (splitting them over the CPU devices did not pay: see
docs/LEARNING.md): a stopped run's state is frozen (`jnp.where`) while the others go on. With
`TrainOptions(shrink_batch=True)`, once the runs still going fit a smaller batch (a power of
two: 16, 8, 4, 2, 1), the next chunks train only those (gathered along the run axis; the
stopped runs' frozen states are left where they are), so the batch stops doing the stopped
runs' arithmetic. Each batch size compiles once per shape of the training sets, which pays
where the same shapes train again and again (active learning's retrainings) and can cost
more than it saves in a single call (docs/LEARNING.md). The results are the same either way.
"""

import dataclasses
import hashlib
import io
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Bool, Float, Int

from .._io import atomic_write
from ._models import AbstractPolicyModel, model_count, stack_models, trainable_filter, unstack_models
from ._normalisation import DTYPE
from ._samples import TrainingSet, stack_sets


@dataclasses.dataclass(frozen=True)
class TrainOptions:
    """Training hyperparameters (defaults: the paper's where it gives them).

    - `learning_rate`: Adam's step size (paper: 0.01).
    - `max_epochs`: cap on the epochs of a run (>= 1).
    - `patience`: accumulated rising-validation epochs that stop a run (paper: 500).
    - `chunk_epochs`: epochs per compiled call (progress is reported between chunks).
    - `trajectory_weight`: co-state network only: weight of the `lambda_v` trajectory term
      next to the normalised-structure error (see `CostateNetwork.training_loss`).
    - `shrink_batch`: train only the runs still going once they fit a smaller power-of-two
      batch (module docstring); the same results, less arithmetic, more compilations.
    """

    learning_rate: float = 0.01
    max_epochs: int = 20000
    patience: int = 500
    chunk_epochs: int = 50
    trajectory_weight: float = 1.0
    shrink_batch: bool = False

    def __post_init__(self):
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"TrainOptions: `learning_rate` must be > 0, got {self.learning_rate!r}")
        for name in ("max_epochs", "patience", "chunk_epochs"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"TrainOptions: `{name}` must be an integer >= 1, got {value!r}")
        if not (np.isfinite(self.trajectory_weight) and self.trajectory_weight >= 0):
            raise ValueError(f"TrainOptions: `trajectory_weight` must be >= 0, got {self.trajectory_weight!r}")
        if not isinstance(self.shrink_batch, bool):
            raise ValueError(f"TrainOptions: `shrink_batch` must be True or False, got {self.shrink_batch!r}")


class TrainHistory(eqx.Module):
    """Per run (leading run axis from `train_many`):

    - `epochs`: epochs run (the stop epoch).
    - `best_epoch`: epoch of the returned parameters (0: the initial ones).
    - `best_validation`: their validation error.
    - `rises`: rising-validation epochs accumulated at the stop.
    - `stopped_early`: `rises` reached `patience` (else `max_epochs` ended the run).
    - `train_loss (max_epochs,)`, `validation (max_epochs,)`: per epoch (entry `e - 1` for
      epoch `e`; the training loss is that of the parameters before the epoch's step), NaN
      after the stop.
    """

    epochs: Int[Array, ""]
    best_epoch: Int[Array, ""]
    best_validation: Float[Array, ""]
    rises: Int[Array, ""]
    stopped_early: Bool[Array, ""]
    train_loss: Float[Array, " max_epochs"]
    validation: Float[Array, " max_epochs"]


class _State(eqx.Module):
    params: AbstractPolicyModel  # the trainable arrays (None elsewhere)
    best: AbstractPolicyModel
    opt_state: optax.OptState
    epoch: Int[Array, ""]
    prev_validation: Float[Array, ""]
    best_validation: Float[Array, ""]
    best_epoch: Int[Array, ""]
    rises: Int[Array, ""]
    done: Bool[Array, ""]
    train_loss: Float[Array, " max_epochs"]
    validation: Float[Array, " max_epochs"]


def training_loss(model: AbstractPolicyModel, train_set: TrainingSet, options: TrainOptions = TrainOptions()) -> Float[Array, ""]:
    """The full-batch training loss of one model (`model.training_loss`)."""
    return model.training_loss(train_set, options.trajectory_weight, model.loss_targets(train_set))


def validation_error(model: AbstractPolicyModel, validation_set: TrainingSet) -> Float[Array, ""]:
    """The early-stopping error of one model (`model.validation_error`): value network,
    MSE of normalised values; co-state network, MSE of the `lambda_v` trajectories."""
    return model.validation_error(validation_set)


def _optimizer(options):
    return optax.adam(options.learning_rate)


def _init_one(model, validation_set, options):
    params, frozen = eqx.partition(model, trainable_filter(model))
    val = model.validation_error(validation_set).astype(DTYPE)
    nan = jnp.full((options.max_epochs,), jnp.nan, DTYPE)
    return _State(
        params=params,
        best=params,
        opt_state=_optimizer(options).init(params),
        epoch=jnp.asarray(0, jnp.int32),
        prev_validation=val,
        best_validation=val,
        best_epoch=jnp.asarray(0, jnp.int32),
        rises=jnp.asarray(0, jnp.int32),
        done=jnp.asarray(False),
        train_loss=nan,
        validation=nan,
    ), frozen


def _chunk_one(state, frozen, train_set, validation_set, options):
    optimizer = _optimizer(options)

    targets = eqx.combine(state.params, frozen).loss_targets(train_set)  # once, outside the epoch loop

    def loss_fn(params):
        return eqx.combine(params, frozen).training_loss(train_set, options.trajectory_weight, targets)

    def epoch(s, _):
        loss, grads = eqx.filter_value_and_grad(loss_fn)(s.params)
        updates, opt_state = optimizer.update(grads, s.opt_state, s.params)
        params = eqx.apply_updates(s.params, updates)
        val = eqx.combine(params, frozen).validation_error(validation_set).astype(DTYPE)
        e = s.epoch + 1
        rose = val > s.prev_validation
        better = val < s.best_validation
        rises = s.rises + rose.astype(jnp.int32)
        new = _State(
            params=params,
            best=jax.tree.map(lambda a, b: jnp.where(better, a, b), params, s.best),
            opt_state=opt_state,
            epoch=e,
            prev_validation=val,
            best_validation=jnp.where(better, val, s.best_validation),
            best_epoch=jnp.where(better, e, s.best_epoch),
            rises=rises,
            done=(rises >= options.patience) | (e >= options.max_epochs),
            train_loss=s.train_loss.at[s.epoch].set(loss.astype(DTYPE)),
            validation=s.validation.at[s.epoch].set(val),
        )
        active = ~s.done
        kept = jax.tree.map(lambda a, b: jnp.where(active, a, b), new, s)
        return kept, None

    state, _ = jax.lax.scan(epoch, state, None, length=options.chunk_epochs)
    return state


@eqx.filter_jit
def _init_many(models, validation_set, options):
    return eqx.filter_vmap(lambda m: _init_one(m, validation_set, options))(models)


@eqx.filter_jit
def _chunk_many(state, frozen, train_sets, validation_set, options):
    return eqx.filter_vmap(lambda s, f, d: _chunk_one(s, f, d, validation_set, options))(state, frozen, train_sets)


def _batch_size(going: int, runs: int) -> int:
    """The batch that trains `going` unstopped runs of `runs`: the smallest power of two
    `>= going`, or all `runs` when that is not smaller."""
    return min(runs, 1 << max(going - 1, 0).bit_length())


@eqx.filter_jit
def _take_rows(tree, rows):
    return jax.tree.map(lambda a: a[rows] if eqx.is_array(a) else a, tree)


@eqx.filter_jit
def _put_rows(tree, sub, rows):
    return jax.tree.map(lambda a, b: a.at[rows].set(b) if eqx.is_array(a) else a, tree, sub)


def _check(models, train_sets, validation_set):
    R = model_count(models)
    if R is None:
        raise ValueError("train_many: `models` must be stacked (stack_models / make_models)")
    if train_sets.weight.ndim != 2 or train_sets.weight.shape[0] != R:
        raise ValueError(
            f"train_many: `train_sets` must be stacked with {R} runs (stack_sets), got weight shape "
            f"{tuple(train_sets.weight.shape)}"
        )
    if validation_set.weight.ndim != 1:
        raise ValueError("train_many: `validation_set` must be one unstacked set, shared by every run")
    if not np.all(np.asarray(train_sets.count()) > 0):
        raise ValueError("train_many: every training set needs at least one sample")
    if not float(np.asarray(validation_set.count())) > 0:
        raise ValueError("train_many: the validation set has no samples")


ProgressFn = Callable[[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray], None]


def train_many(
    models: AbstractPolicyModel,
    train_sets: TrainingSet,
    validation_set: TrainingSet,
    options: TrainOptions = TrainOptions(),
    *,
    progress: ProgressFn | None = None,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_seconds: float = 30.0,
) -> tuple[AbstractPolicyModel, TrainHistory]:
    """Train `R` runs together under `vmap` (module docstring).

    **Arguments:**
    - `models`: `R` stacked initial models (`make_models`, `stack_models`; warm start:
      previously trained ones). Their normalisation is kept.
    - `train_sets`: `R` stacked training sets of one size (`stack_sets`).
    - `validation_set`: one set shared by every run (`training_set(..., trajectories=True)`).
    - `options`: `TrainOptions`.
    - `progress`: optional `progress(epoch, train_loss (R,), validation (R,), rises (R,),
      done (R,))`, called after every chunk with each run's latest figures.
    - `checkpoint`: optional file for the training state: written (atomically) after a
      chunk once `checkpoint_seconds` have passed since the last write, and after the
      last chunk. Where it exists at the start and was written by a training of the same
      models, sets and options (a fingerprint of all of them), training resumes from it,
      and the result is the uninterrupted one's (each chunk is a function of the state
      before it); a file of another training is refused.

    **Returns:** `(models, history)`: the stacked best-validation models and a
    `TrainHistory` with a leading run axis.

    **Raises:** `ValueError` for inconsistent inputs, or a `checkpoint` of another
    training or not a training checkpoint.
    """
    _check(models, train_sets, validation_set)
    state, frozen = _init_many(models, validation_set, options)
    R = int(state.done.shape[0])
    batch = np.arange(R)  # the runs the compiled chunks train (all, or the ones still going)
    if checkpoint is not None:
        checkpoint = Path(checkpoint)
        fingerprint = _fingerprint(models, train_sets, validation_set, options)
        if checkpoint.exists():
            state, batch = _load_progress(checkpoint, fingerprint, state)
        saved = time.monotonic()
    working = (state, frozen, train_sets) if batch.size == R else _take_rows((state, frozen, train_sets), batch)
    while not np.asarray(state.done).all():
        sub = _chunk_many(*working, validation_set, options)
        state = sub if batch.size == R else _put_rows(state, sub, batch)
        done = np.asarray(state.done)
        size = _batch_size(int(np.count_nonzero(~done)), R) if options.shrink_batch else R
        if not done.all() and size < batch.size:  # train only the runs still going (padded with stopped ones)
            batch = np.concatenate([np.flatnonzero(~done), np.flatnonzero(done)])[:size]
            working = _take_rows((state, frozen, train_sets), batch)
        else:
            working = (sub, *working[1:])
        if checkpoint is not None and (done.all() or time.monotonic() - saved >= checkpoint_seconds):
            _save_progress(checkpoint, fingerprint, state, batch)
            saved = time.monotonic()
        if progress is not None:
            epochs = np.asarray(state.epoch)
            last = np.maximum(epochs - 1, 0)
            rows = np.arange(epochs.shape[0])
            progress(int(epochs.max()), np.asarray(state.train_loss)[rows, last],
                     np.asarray(state.validation)[rows, last], np.asarray(state.rises), done)  # fmt: skip
    trained = eqx.combine(state.best, frozen)
    history = TrainHistory(
        epochs=state.epoch,
        best_epoch=state.best_epoch,
        best_validation=state.best_validation,
        rises=state.rises,
        stopped_early=state.rises >= options.patience,
        train_loss=state.train_loss,
        validation=state.validation,
    )
    return trained, history


PROGRESS_FORMAT = "nash_jax.training_progress/1"


def _fingerprint(models, train_sets, validation_set, options) -> str:
    """SHA-256 of everything a training's result depends on."""
    digest = hashlib.sha256(repr(options).encode())
    for tree in (models, train_sets, validation_set):
        buffer = io.BytesIO()
        eqx.tree_serialise_leaves(buffer, eqx.filter(tree, eqx.is_array))
        digest.update(buffer.getvalue())
    return digest.hexdigest()


def _save_progress(path: Path, fingerprint: str, state, batch: np.ndarray) -> None:
    buffer = io.BytesIO()
    eqx.tree_serialise_leaves(buffer, state)
    header = {"format": PROGRESS_FORMAT, "fingerprint": fingerprint, "batch": batch.tolist()}
    atomic_write(path, json.dumps(header).encode() + b"\n" + buffer.getvalue())


def _load_progress(path: Path, fingerprint: str, template):
    line, _, payload = path.read_bytes().partition(b"\n")
    try:
        header = json.loads(line.decode())
        state = eqx.tree_deserialise_leaves(io.BytesIO(payload), template)
        batch = np.asarray(header["batch"], dtype=np.int64)
        ok = header.get("format") == PROGRESS_FORMAT
    except Exception:  # noqa: BLE001 - any unreadable file is refused below
        ok = False
    if not ok:
        raise ValueError(f"train_many: `checkpoint` {path} is not a readable training checkpoint; remove it")
    if header.get("fingerprint") != fingerprint:
        raise ValueError(
            f"train_many: `checkpoint` {path} holds the progress of another training (other models, "
            "data or options); remove it or give another path"
        )
    return state, batch


def train(
    model: AbstractPolicyModel,
    train_set: TrainingSet,
    validation_set: TrainingSet,
    options: TrainOptions = TrainOptions(),
    *,
    progress: ProgressFn | None = None,
) -> tuple[AbstractPolicyModel, TrainHistory]:
    """Train one model (`train_many` with one run).

    **Arguments:** as `train_many`, for one unstacked `model` and `train_set`.

    **Returns:** `(model, history)`, unstacked.
    """
    if model_count(model) is not None:
        raise ValueError("train: `model` must be one unstacked model; use train_many for a stack")
    if train_set.weight.ndim != 1:
        raise ValueError("train: `train_set` must be one unstacked set; use train_many for a stack")
    models, history = train_many(stack_models([model]), stack_sets([train_set]), validation_set, options,
                                 progress=progress)  # fmt: skip
    return unstack_models(models)[0], jax.tree.map(lambda a: a[0], history)
