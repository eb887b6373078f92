"""The paper's experiment: collision % and co-state error against training-set size for
the value network, the statically trained co-state network and the actively trained one
(paper, Case Study and Fig. 3; docs/RESULTS.md).

Layout of an experiment directory `OUT`:

- `config.json`: the `ExperimentConfig` and the dataset's manifest hash; a rerun with
  another configuration or dataset is refused.
- `results/<method>-<size>.json`: one finished unit (method, size): every run's
  collision %, co-state error, minimum gaps and training history. Written atomically once
  its `runs` runs (trained together under `vmap`) are evaluated, so a killed experiment
  restarts from the last finished unit; a unit is never redone or duplicated.
- `models/<method>-<size>.eqx`: the unit's trained models (`nash_jax.learn.save_models`).
- `active/iter-<k>.eqx`, `active/iter-<k>.npz`: the active learners after iteration `k`
  (models, then the state as the commit marker), so the active chain resumes from its
  last finished iteration.
- `mpc/closed_loop.json`, `mpc/closed_loop.npz`: the solver in the loop
  (`ExperimentConfig.solver_in_the_loop`): `nash_jax.mpc_closed_loop` from every test
  state with the models' control period, its collision % and every re-solve's
  convergence (JSON, written last: the commit marker) and its trajectories (for Fig. 4).
  It does not depend on the training sizes, so it runs once per experiment.
- `report/`: `summary.json`, `RESULTS.md`, `fig3a_collisions.png`, `fig3b_costate_error.png`,
  `fig4_trajectories.png`, rebuilt from `results/` and `mpc/` at the end of every call.

Each run `r` draws a permutation of the training pool (seeded by `(seed, r)`); the static
training set of size `n` is its first `n` trajectories (nested across sizes, as the same
run grows its data). The active learners start from the static co-state networks of the
smallest size (same data, same parameters) and grow by Alg. 1 (`nash_jax.learn._active`),
warm-started.
"""

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import jax
import numpy as np

from .._io import atomic_savez, atomic_write as _atomic_write
from .._mpc import mpc_closed_loop, progress_log
from ..data._dataset import load_dataset
from ..data._structure import trajectory_structure
from ..learn import _active
from ..learn._checkpoint import load_models, save_models
from ..learn._closed_loop import CONTROL_PERIOD, closed_loop, costate_error
from ..learn._models import make_models
from ..learn._samples import stack_sets, training_set
from ..learn._train import TrainOptions, train_many

METHODS = ("value", "static", "active")
"""`value`: value network; `static`: co-state network on Latin-hypercube data; `active`:
co-state network grown by PMP-compliance active learning."""

KIND = {"value": "value", "static": "costate", "active": "costate"}


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """What to run.

    - `sizes`: training-set sizes (BVP solutions), increasing.
    - `runs`: independent experiments per (method, size).
    - `methods`: a subset of `METHODS` (`active` needs `static`).
    - `seed`: seeds the data subsets, initialisations and acquisition draws.
    - `max_epochs`, `patience`: training (`TrainOptions`; patience is the paper's 500).
    - `candidates`, `picks`, `spare`: Alg. 1 (`ActiveOptions`).
    - `figure_size`: the size whose trajectories Fig. 4 draws (default: 250 if run, else
      the largest).
    - `solver_in_the_loop`: also run receding-horizon Nash control (the game re-solved
      every control period, `nash_jax.mpc_closed_loop`) from the test states: the fourth
      row of Fig. 3 / 4, the closed loop no network approximates.
    """

    sizes: tuple[int, ...] = (50, 100, 150, 200, 250, 300)
    runs: int = 20
    methods: tuple[str, ...] = METHODS
    seed: int = 0
    max_epochs: int = 10000
    patience: int = 500
    candidates: int = 50
    picks: int = 10
    spare: int = 2
    figure_size: int | None = None
    solver_in_the_loop: bool = True

    def __post_init__(self):
        sizes = tuple(int(s) for s in self.sizes)
        object.__setattr__(self, "sizes", sizes)
        object.__setattr__(self, "methods", tuple(self.methods))
        if not sizes or any(s < 1 for s in sizes) or list(sizes) != sorted(set(sizes)):
            raise ValueError(f"ExperimentConfig: `sizes` must be increasing positive integers, got {self.sizes}")
        if self.runs < 1:
            raise ValueError(f"ExperimentConfig: `runs` must be >= 1, got {self.runs}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise ValueError(f"ExperimentConfig: `methods` must be a non-empty subset of {METHODS}, got {self.methods}")
        if "active" in self.methods and "static" not in self.methods:
            raise ValueError("ExperimentConfig: method `active` starts from `static`'s smallest size; include `static`")
        if self.figure_size is not None and self.figure_size not in sizes:
            raise ValueError(f"ExperimentConfig: `figure_size` must be one of `sizes` {sizes}, got {self.figure_size}")
        TrainOptions(max_epochs=self.max_epochs, patience=self.patience)
        _active.ActiveOptions(self.candidates, self.picks, self.spare)

    @property
    def train_options(self) -> TrainOptions:
        return TrainOptions(max_epochs=self.max_epochs, patience=self.patience)

    @property
    def active_train_options(self) -> TrainOptions:
        """The retrainings' options: `train_options`, shrinking the batch as runs stop (each
        target size's retrainings share their shapes, so each batch size compiles once)."""
        return dataclasses.replace(self.train_options, shrink_batch=True)

    @property
    def active_options(self) -> _active.ActiveOptions:
        return _active.ActiveOptions(self.candidates, self.picks, self.spare)

    def to_json(self) -> dict:
        return dataclasses.asdict(self) | {"sizes": list(self.sizes), "methods": list(self.methods)}


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


def _save_models(path: Path, models, metadata: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    save_models(path, models, metadata=metadata)


def _unit_path(out: Path, method: str, size: int) -> Path:
    return out / "results" / f"{method}-{size:04d}.json"


class _Context:
    """The loaded data an experiment needs, prepared once."""

    def __init__(self, data_dir: Path, game, config: ExperimentConfig, log):
        t = time.perf_counter()
        ds = load_dataset(data_dir, game)
        self.ds, self.game, self.times = ds, game, ds.times
        for name in ("train", "acquisition", "test", "validation"):
            if name not in ds.splits:
                raise ValueError(f"experiment: dataset {data_dir} has no {name!r} split")
        self.train = ds["train"]
        self.test = ds["test"]
        self.pool_x0 = ds["acquisition"]["x0"]
        N = len(self.train["x0"])
        if config.sizes[-1] > N:
            raise ValueError(f"experiment: the largest size {config.sizes[-1]} exceeds the training pool ({N} trajectories)")
        self.structure = trajectory_structure(self.train, game)
        self.validation = training_set(ds["validation"], game, self.times, trajectories=True)
        self.permutations = [np.random.default_rng([config.seed, r]).permutation(N) for r in range(config.runs)]
        self.samples_per_solution = len(self.times)
        self.manifest_sha = hashlib.sha256(json.dumps(ds.manifest, sort_keys=True).encode()).hexdigest()
        log(f"loaded {data_dir}: train pool {N}, acquisition pool {len(self.pool_x0)}, test {len(self.test['x0'])}, "
            f"validation {len(ds['validation']['x0'])} ({time.perf_counter() - t:.1f} s, structure fits included)")  # fmt: skip

    def static_sets(self, size: int):
        cap = size * self.samples_per_solution
        return stack_sets([
            training_set(self.train, self.game, self.times, indices=p[:size], structure=self.structure, capacity=cap)
            for p in self.permutations
        ])  # fmt: skip


def _evaluate(models, ctx: _Context, history, n_samples, seconds) -> dict:
    cl = closed_loop(models, ctx.game, ctx.test["x0"])
    err = np.asarray(costate_error(models, ctx.test, ctx.game, ctx.times))
    return {
        "collision_percent": np.asarray(cl.collision_percent).tolist(),
        "costate_error": err.tolist(),  # (runs, P, 2): MSE of (lambda_i[d_i], lambda_i[v_i])
        "min_gap_median": np.median(np.asarray(cl.min_gap), axis=1).tolist(),
        "epochs": np.asarray(history.epochs).tolist() if history is not None else None,
        "best_validation": np.asarray(history.best_validation).tolist() if history is not None else None,
        "stopped_early": np.asarray(history.stopped_early).tolist() if history is not None else None,
        "training_samples": np.asarray(n_samples).tolist(),
        "seconds": seconds,
    }


def _progress(log, label):
    state = {"last": 0.0}

    def progress(epoch, train_loss, validation, rises, done):
        now = time.perf_counter()
        if now - state["last"] >= 10.0:
            state["last"] = now
            log(f"  {label}: epoch {epoch}, train loss median {np.median(train_loss):.4g}, validation median "
                f"{np.median(validation):.4g}, rising epochs {int(np.min(rises))}-{int(np.max(rises))}, "
                f"{int(np.sum(done))}/{len(done)} runs stopped")  # fmt: skip

    return progress


def _static_unit(out: Path, ctx: _Context, config: ExperimentConfig, method: str, size: int, log) -> None:
    t = time.perf_counter()
    sets = ctx.static_sets(size)
    keys = jax.random.split(jax.random.key(config.seed * 1000 + size + (0 if method == "value" else 1)), config.runs)
    models = make_models(KIND[method], ctx.game, sets, keys)
    models, history = train_many(models, sets, ctx.validation, config.train_options,
                                 progress=_progress(log, f"{method} {size}"))  # fmt: skip
    _save_models(out / "models" / f"{method}-{size:04d}.eqx", models, {"method": method, "size": size})
    record = _evaluate(models, ctx, history, sets.weight.sum(axis=1), time.perf_counter() - t)
    _write_json(_unit_path(out, method, size), {"method": method, "size": size, **record})


def _save_active(out: Path, models, state: _active.ActiveState) -> None:
    k = state.iteration
    _save_models(out / "active" / f"iter-{k:03d}.eqx", models, {"iteration": k})
    arrays = {"iteration": np.asarray(k), "pool": state.pool, "solutions": state.solutions, "failed": state.failed}
    for r, (chosen, samples) in enumerate(zip(state.chosen, state.samples)):
        arrays[f"chosen/{r}"] = np.asarray(chosen, dtype=float).reshape(-1, 2)
        for key, a in (samples or {}).items():
            arrays[f"samples/{r}/{key}"] = a
    atomic_savez(out / "active" / f"iter-{k:03d}.npz", **arrays)


def _load_active(out: Path, runs: int):
    """The latest committed active state and its models, or `None`."""
    files = sorted((out / "active").glob("iter-*.npz"))
    if not files:
        return None
    path = files[-1]
    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    k = int(data["iteration"])
    samples = []
    chosen = []
    for r in range(runs):
        prefix = f"samples/{r}/"
        s = {key[len(prefix):]: a for key, a in data.items() if key.startswith(prefix)}
        samples.append(s or None)
        chosen.append([(int(i), float(t0)) for i, t0 in data[f"chosen/{r}"]])
    state = _active.ActiveState(k, data["pool"], data["solutions"], data["failed"], chosen, samples)
    models, _ = load_models(out / "active" / f"iter-{k:03d}.eqx")
    return models, state


def _active_chain(out: Path, ctx: _Context, config: ExperimentConfig, log) -> None:
    sizes = config.sizes
    n0 = sizes[0]
    todo = [s for s in sizes[1:] if not _unit_path(out, "active", s).exists()]
    if not _unit_path(out, "active", n0).exists():
        static = json.loads(_unit_path(out, "static", n0).read_text())
        _write_json(_unit_path(out, "active", n0), static | {"method": "active", "note": "the static networks of this size (the active learners' start)"})
    if not todo:
        return
    initial_sets = ctx.static_sets(n0)
    loaded = _load_active(out, config.runs)
    if loaded is None:
        models, _ = load_models(out / "models" / f"static-{n0:04d}.eqx")
        state = _active.initial_state(config.runs, len(ctx.pool_x0), np.full(config.runs, n0))
        log(f"active: starting from the static co-state networks of size {n0}")
    else:
        models, state = loaded
        log(f"active: resuming after iteration {state.iteration} ({state.solutions.min()}-{state.solutions.max()} solutions per run)")
    seconds = 0.0
    for target in sizes[1:]:
        # padded to this size's samples only (not the largest's): the retrainings on the
        # way to a smaller size cost less; one compiled training program per size
        capacity = target * ctx.samples_per_solution
        history = None
        while state.solutions.min() < target:
            t = time.perf_counter()
            models, state, history = _active.active_iteration(
                models, state, initial_sets, ctx.validation, ctx.game, ctx.pool_x0, ctx.times, target,
                seed=config.seed, capacity=capacity, options=config.active_options,
                train_options=config.active_train_options, log=log,
            )  # fmt: skip
            _save_active(out, models, state)
            seconds += time.perf_counter() - t
            if state.iteration > 10 * len(ctx.pool_x0):
                raise RuntimeError("active learning: no progress (every picked game failed to converge)")
        if not _unit_path(out, "active", target).exists():
            t = time.perf_counter()
            _save_models(out / "models" / f"active-{target:04d}.eqx", models, {"method": "active", "size": target})
            sets = _active.training_sets(initial_sets, state, ctx.game, ctx.times, capacity)
            record = _evaluate(models, ctx, history, sets.weight.sum(axis=1), seconds + time.perf_counter() - t)
            record["failed_solves"] = state.failed.tolist()
            record["iterations"] = state.iteration
            _write_json(_unit_path(out, "active", target), {"method": "active", "size": target, **record})
            seconds = 0.0
            log(f"active {target}: collision % median {np.median(record['collision_percent']):.2f}")


MPC_RECORD = Path("mpc") / "closed_loop.json"
MPC_TRAJECTORIES = Path("mpc") / "closed_loop.npz"


def _mpc_unit(out: Path, ctx: _Context, log) -> None:
    """The solver in the loop from every test state (`mpc_closed_loop`, the models'
    control period), unless already recorded: its trajectories, then its record."""
    if (out / MPC_RECORD).exists():
        return
    x0 = np.asarray(ctx.test["x0"], float)
    log(f"solver in the loop: {len(x0)} test states, re-solved every {CONTROL_PERIOD:g} s")
    t = time.perf_counter()
    r = mpc_closed_loop(ctx.game, x0, CONTROL_PERIOD, progress=progress_log(log))
    seconds = time.perf_counter() - t
    (out / MPC_TRAJECTORIES).parent.mkdir(parents=True, exist_ok=True)
    atomic_savez(out / MPC_TRAJECTORIES, states=np.asarray(r.states), collided=np.asarray(r.collided))
    record = {"method": "solver in the loop", "dt": CONTROL_PERIOD, "n_states": int(x0.shape[0]),
              **r.summary(), "seconds": seconds}  # fmt: skip
    _write_json(out / MPC_RECORD, record)
    log(f"solver in the loop: collision % {record['collision_percent']:.2f}, {record['re_solves_converged']} of "
        f"{record['re_solves']} re-solves converged, {seconds:.0f} s")  # fmt: skip


def run_experiment(out, data_dir, game, config: ExperimentConfig = ExperimentConfig(), *, log=print) -> dict:
    """Run (or resume) the experiment and write its report (module docstring).

    **Arguments:**
    - `out`: the experiment directory.
    - `data_dir`: a dataset with `train`, `acquisition`, `test`, `validation` splits
      (`nash-jax data`).
    - `game`: the game the dataset was made for.
    - `config`: `ExperimentConfig`.
    - `log`: a `print`-like callable for progress lines.

    **Returns:** the summary dict (also `report/summary.json`).

    **Raises:** `ValueError` if `out` holds an experiment with another configuration or
    dataset.
    """
    from ._report import write_report

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    ctx = _Context(Path(data_dir), game, config, log)
    header = {"config": config.to_json(), "dataset_manifest_sha256": ctx.manifest_sha, "data_dir": str(data_dir)}
    cfg_path = out / "config.json"
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        # a field added since `old` was written counts as its default
        if {**ExperimentConfig().to_json(), **old.get("config", {})} != header["config"] or old.get("dataset_manifest_sha256") != ctx.manifest_sha:
            raise ValueError(
                f"experiment: {out} holds an experiment with another configuration or dataset "
                f"({old.get('config')} on {old.get('data_dir')}); use another --out"
            )
    else:
        _write_json(cfg_path, header)
    for method in ("value", "static"):
        if method not in config.methods:
            continue
        for size in config.sizes:
            if _unit_path(out, method, size).exists():
                continue
            log(f"{method} network, size {size}: training {config.runs} runs")
            _static_unit(out, ctx, config, method, size, log)
            rec = json.loads(_unit_path(out, method, size).read_text())
            log(f"{method} {size}: collision % median {np.median(rec['collision_percent']):.2f}, "
                f"{rec['seconds']:.0f} s")  # fmt: skip
    if "active" in config.methods:
        _active_chain(out, ctx, config, log)
    if config.solver_in_the_loop:
        _mpc_unit(out, ctx, log)
    summary = write_report(out, ctx, config, wall_seconds=time.perf_counter() - start)
    return summary
