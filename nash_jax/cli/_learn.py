"""`nash-jax train` and `nash-jax evaluate` (registered by `nash_jax.cli`; docs/LEARNING.md).

    nash-jax train --data DIR --model {value,costate} --n-train N --runs R --out DIR
    nash-jax evaluate --model DIR --data DIR [--out DIR]

`train` writes `DIR/models.eqx` (the stacked best-validation models, `save_models`, with
the game they were trained on), `DIR/train.json` (options, data, per-run summary, timings)
and `DIR/history.npz` (per-epoch curves); while it trains, `DIR/.train-progress.eqx` holds
the state after the latest chunks, so a killed `train` rerun with the same arguments
resumes where it was and ends with the same models. `evaluate` writes `evaluation.json` and `evaluation.png` (the paper's Fig. 4).
"""

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from .._io import atomic_savez, atomic_write as _atomic_write, game_metadata
from ..games._intersection import intersection_from_params

MODEL_FILE = "models.eqx"
TRAIN_FILE = "train.json"
HISTORY_FILE = "history.npz"
EVALUATION_FILE = "evaluation.json"
FIGURE_FILE = "evaluation.png"
CHECKPOINT_SECONDS = 30.0
"""Seconds of training between two saves of the training state (`PROGRESS_FILE`)."""
PROGRESS_FILE = ".train-progress.eqx"
"""The training state `train` saves after its chunks (`train_many`'s `checkpoint`): a
killed `train` rerun with the same arguments resumes from it; removed once done."""


def register(sub) -> None:
    """Add `train` and `evaluate` to the `nash-jax` parser's `sub` (subparsers)."""
    from . import _nonnegative_float, _nonnegative_int, _positive_float, _positive_int

    t = sub.add_parser(
        "train",
        help="train value or co-state networks on a dataset (R runs in one vmapped program)",
        description="Train R runs of the paper's value network or co-state network on N "
        "trajectories of the dataset's train split (each run its own random subset and "
        "initial weights; all N when N is the split's size), full-batch Adam, early "
        "stopping on the validation split (docs/LEARNING.md).",
    )
    t.add_argument("--data", type=Path, required=True, help="dataset directory (nash-jax data)")
    t.add_argument("--model", choices=("value", "costate"), required=True, help="model kind")
    t.add_argument("--n-train", type=_positive_int, required=True,
                   help="training trajectories per run (<= the train split's size)")  # fmt: skip
    t.add_argument("--runs", type=_positive_int, default=1, help="independent runs (default 1)")
    t.add_argument("--out", type=Path, required=True, help="output directory")
    t.add_argument("--seed", type=_nonnegative_int, default=0, help="seed of subsets and initial weights (default 0)")
    t.add_argument("--max-epochs", type=_positive_int, default=20000, help="epoch cap per run (default 20000)")
    t.add_argument("--patience", type=_positive_int, default=500,
                   help="accumulated rising-validation epochs that stop a run (default 500)")  # fmt: skip
    t.add_argument("--learning-rate", type=_positive_float, default=0.01, help="Adam step (default 0.01)")
    t.add_argument("--trajectory-weight", type=_nonnegative_float, default=1.0,
                   help="co-state network: weight of the lambda_v trajectory loss term (default 1)")  # fmt: skip
    t.add_argument("--chunk-epochs", type=_positive_int, default=50,
                   help="epochs per compiled call, between progress reports (default 50)")  # fmt: skip
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.set_defaults(handler=_train)

    e = sub.add_parser(
        "evaluate",
        help="closed-loop collision %% and co-state error of trained models on the test split",
        description="Roll out every trained model in closed loop from the test split's "
        "initial states (u_i = clip(0.5 lambda_hat_i[v_i], -5, 10), dt = 0.03 s over "
        "[0, T]), count collisions, and measure the co-state error at current time "
        "against the BVP solutions; write JSON and the paper's Fig. 4. With "
        "--solver-in-the-loop, also the receding-horizon Nash control of the same states "
        "(the game re-solved from the current state every control period) as a row of both.",
    )
    e.add_argument("--model", type=Path, required=True, help="directory written by `nash-jax train` (or its models.eqx)")
    e.add_argument("--data", type=Path, required=True, help="dataset directory")
    e.add_argument("--split", default="test", help="split to evaluate on (default test)")
    e.add_argument("--out", type=Path, default=None, help="output directory (default: the model directory)")
    e.add_argument("--dt", type=_positive_float, default=0.03, help="control period in s (default 0.03)")
    e.add_argument("--max-panels", type=_positive_int, default=20,
                   help="models drawn in the figure besides the ground truth (default 20)")  # fmt: skip
    e.add_argument("--solver-in-the-loop", action="store_true",
                   help="also re-solve the game every period from the current state (nash_jax.mpc_closed_loop)")  # fmt: skip
    e.set_defaults(handler=_evaluate)


def _usage(message: str):
    from . import _UsageError

    return _UsageError(message)


def writable_directory(path: Path, flag: str) -> Path:
    from . import writable_directory

    return writable_directory(path, flag)


def _write_json(path: Path, obj) -> None:
    _atomic_write(path, (json.dumps(obj, indent=1) + "\n").encode())


def _game_of(data: Path):
    """The intersection game a dataset was generated for (its manifest's parameters)."""
    try:
        manifest = json.loads((data / "manifest.json").read_text())
        game = manifest["config"]["game"]
        params = game["params"]
    except FileNotFoundError:
        raise _usage(f"--data {str(data)!r}: no dataset there (no manifest.json)") from None
    except (json.JSONDecodeError, KeyError, TypeError):
        raise _usage(f"--data {str(data)!r}: manifest.json is not a nash_jax dataset manifest") from None
    if game.get("class") != "IntersectionGame":
        raise _usage(f"--data {str(data)!r}: a {game.get('class')!r} dataset; train/evaluate need the intersection game")
    try:
        return intersection_from_params(params)
    except (KeyError, TypeError, ValueError) as e:
        raise _usage(f"--data {str(data)!r}: the manifest's game parameters are unusable ({e})") from None


def _load(data: Path):
    """`(game, dataset)` of a dataset directory, verified by `load_dataset`."""
    import nash_jax

    game = _game_of(data)
    try:
        return game, nash_jax.load_dataset(data, game)
    except (FileNotFoundError, ValueError) as e:
        raise _usage(f"--data {str(data)!r}: {e}") from None


def _data_hash(data: Path) -> str:
    return hashlib.sha256((data / "manifest.json").read_bytes()).hexdigest()


def _subset(split: dict, rows: np.ndarray) -> dict:
    n = split["grid_index"].shape[0]
    return {k: v[rows] for k, v in split.items() if isinstance(v, np.ndarray) and v.shape[:1] == (n,)}


def _train(args: argparse.Namespace) -> int:
    import jax
    from tqdm.auto import tqdm

    from nash_jax.data import trajectory_structure

    from ..learn import _checkpoint, _models, _samples, _train as train_mod

    try:
        options = train_mod.TrainOptions(
            learning_rate=args.learning_rate, max_epochs=args.max_epochs, patience=args.patience,
            chunk_epochs=min(args.chunk_epochs, args.max_epochs), trajectory_weight=args.trajectory_weight,
        )  # fmt: skip
    except ValueError as e:
        raise _usage(str(e)) from None
    game, ds = _load(args.data)
    for name in ("train", "validation"):
        if name not in ds.splits or not ds[name]:
            raise _usage(f"--data {str(args.data)!r} has no {name!r} split")
    n_total = ds["train"]["grid_index"].shape[0]
    if args.n_train > n_total:
        raise _usage(f"--n-train must be <= the train split's {n_total} trajectories, got {args.n_train}")
    writable_directory(args.out, "--out")
    start = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    subsets = [
        np.arange(n_total) if args.n_train == n_total else np.sort(rng.choice(n_total, args.n_train, replace=False))
        for _ in range(args.runs)
    ]
    used = np.unique(np.concatenate(subsets))
    print(f"nash-jax train: {args.runs} {args.model} run(s) on {args.n_train} of {n_total} train "
          f"trajectories each; validation {ds['validation']['grid_index'].shape[0]}; fitting co-state "
          f"structures ...", file=sys.stderr, flush=True)  # fmt: skip
    y = np.full((n_total, game.n_players, 4), np.nan)
    y[used] = trajectory_structure(_subset(ds["train"], used), game)
    y_val = trajectory_structure(ds["validation"], game)
    sets = [_samples.training_set(ds["train"], game, ds.times, indices=s, structure=y) for s in subsets]
    capacity = max(s.size for s in sets)
    train_sets = _samples.stack_sets([_samples.pad_set(s, capacity) for s in sets])
    validation = _samples.training_set(ds["validation"], game, ds.times, structure=y_val, trajectories=True)
    keys = jax.random.split(jax.random.key(args.seed), args.runs)
    models = _models.make_models(args.model, game, train_sets, keys)
    prep = time.perf_counter() - start

    bar = tqdm(total=options.max_epochs, unit="epoch", desc=f"train {args.model}", disable=args.no_progress,
               file=sys.stderr, dynamic_ncols=True)  # fmt: skip
    first = []

    def progress(epoch, loss, val, rises, done):
        if not first:
            first.append(time.perf_counter() - t0)
        bar.set_postfix(train=f"{np.median(loss):.4g}", val=f"{np.median(val):.4g}",
                        rises=f"{int(rises.min())}-{int(rises.max())}/{options.patience}",
                        done=f"{int(done.sum())}/{done.size}", refresh=False)  # fmt: skip
        bar.update(max(0, epoch - bar.n))

    t0 = time.perf_counter()
    progress_file = args.out / PROGRESS_FILE
    try:
        trained, history = train_mod.train_many(models, train_sets, validation, options, progress=progress,
                                                checkpoint=progress_file, checkpoint_seconds=CHECKPOINT_SECONDS)  # fmt: skip
    finally:
        bar.close()
    wall = time.perf_counter() - t0

    for stale in (EVALUATION_FILE, FIGURE_FILE):  # of the models this run replaces
        (args.out / stale).unlink(missing_ok=True)
    epochs = np.asarray(history.epochs)
    runs = [
        {
            "run": r,
            "trajectories": int(subsets[r].size),
            "samples": int(np.asarray(sets[r].count())),
            "epochs": int(epochs[r]),
            "best_epoch": int(np.asarray(history.best_epoch)[r]),
            "best_validation": float(np.asarray(history.best_validation)[r]),
            "rises": int(np.asarray(history.rises)[r]),
            "stopped_early": bool(np.asarray(history.stopped_early)[r]),
        }
        for r in range(args.runs)
    ]
    data_info = {
        "path": str(args.data),
        "manifest_sha256": _data_hash(args.data),
        "train_split": "train",
        "validation_split": "validation",
        "n_train": args.n_train,
        "subsets": [s.tolist() for s in subsets],
    }
    summary = {
        "command": ["nash-jax", *getattr(args, "argv", [])],
        "kind": args.model,
        "runs": args.runs,
        "seed": args.seed,
        "options": {k: getattr(options, k) for k in ("learning_rate", "max_epochs", "patience", "chunk_epochs",
                                                       "trajectory_weight")},  # fmt: skip
        "data": data_info,
        "per_run": runs,
        "timing_s": {"preparation": prep, "training": wall, "first_chunk_incl_compile": first[0] if first else None},
    }
    _checkpoint.save_models(args.out / MODEL_FILE, trained, metadata={
        **{k: summary[k] for k in ("command", "kind", "runs", "seed", "options", "data")},
        "game": game_metadata(game),
    })  # fmt: skip
    atomic_savez(args.out / HISTORY_FILE, train_loss=np.asarray(history.train_loss),
                 validation=np.asarray(history.validation), epochs=epochs)  # fmt: skip
    _write_json(args.out / TRAIN_FILE, summary)
    progress_file.unlink(missing_ok=True)  # the run is complete: nothing to resume

    bv = np.asarray(history.best_validation)
    print(f"trained {args.runs} {args.model} run(s) in {wall:.1f} s ({int(epochs.sum())} epochs in all, "
          f"{epochs.min()}-{epochs.max()} per run; {int(np.asarray(history.stopped_early).sum())} stopped early)")  # fmt: skip
    print(f"best validation error: median {np.median(bv):.4g} (min {bv.min():.4g}, max {bv.max():.4g})")
    print(f"wrote {args.out / MODEL_FILE}, {args.out / TRAIN_FILE}, {args.out / HISTORY_FILE}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    import jax

    from nash_jax.data import collisions

    from ..learn import _checkpoint, _closed_loop

    model_path = args.model / MODEL_FILE if args.model.is_dir() else args.model
    if not model_path.is_file():
        raise _usage(f"--model {str(args.model)!r}: no {MODEL_FILE} found")
    game, ds = _load(args.data)
    try:
        models, header = _checkpoint.load_models(model_path, game=game)
    except ValueError as e:
        raise _usage(f"{e}; --data {str(args.data)!r} is of the game above") from None
    _check_train_summary(model_path, header)
    if args.split not in ds.splits or not ds[args.split]:
        raise _usage(f"--data {str(args.data)!r} has no split {args.split!r} (has {sorted(ds.splits)})")
    split = ds[args.split]
    out = args.model if args.model.is_dir() else args.model.parent
    out = args.out if args.out is not None else out
    T = float(np.asarray(game.horizon))
    steps = T / args.dt
    if abs(steps - round(steps)) > 1e-6:
        raise _usage(f"--dt must divide T = {T:g} s, got {args.dt:g}")
    writable_directory(out, "--out")

    x0 = np.asarray(split["x0"], dtype=float)
    t = time.perf_counter()
    result = jax.block_until_ready(_closed_loop.closed_loop(models, game, x0, dt=args.dt))
    first = time.perf_counter() - t
    t = time.perf_counter()
    result = jax.block_until_ready(_closed_loop.closed_loop(models, game, x0, dt=args.dt))
    again = time.perf_counter() - t
    err = np.asarray(_closed_loop.costate_error(models, split, game, ds.times))  # (M, P, 2)
    truth_collided = collisions(game, split["states"])
    pct = np.asarray(result.collision_percent)
    M = pct.shape[0]
    gaps = np.asarray(result.min_gap)
    report = {
        "command": ["nash-jax", *getattr(args, "argv", [])],
        "models": str(model_path),
        "kind": header["kind"],
        "count": M,
        "data": {"path": str(args.data), "manifest_sha256": _data_hash(args.data), "split": args.split},
        "trained_on": header.get("metadata", {}).get("data", {}).get("manifest_sha256"),
        "n_states": int(x0.shape[0]),
        "dt": args.dt,
        "collision_percent": pct.tolist(),
        "collision_percent_mean": float(pct.mean()),
        "collision_percent_std": float(pct.std(ddof=1)) if M > 1 else 0.0,
        "ground_truth_collision_percent": float(100.0 * np.mean(truth_collided)),
        "min_gap_median_m": np.median(gaps, axis=1).tolist(),
        "costate_mse": {
            "layout": "per model, per player i, (lambda_i[d_i], lambda_i[v_i])",
            "per_model": err.tolist(),
            "mean": err.mean(axis=0).tolist(),
        },
        "timing_s": {"closed_loop_first_call_incl_compile": first, "closed_loop_after_compile": again},
    }
    loop = None
    if args.solver_in_the_loop:
        from .._mpc import mpc_closed_loop, progress_log

        t = time.perf_counter()
        loop = mpc_closed_loop(game, x0, args.dt, progress=progress_log(lambda line: print(line, flush=True)))
        report["solver_in_the_loop"] = {**loop.summary(), "seconds": time.perf_counter() - t}
    _write_json(out / EVALUATION_FILE, report)
    _figure(out / FIGURE_FILE, split["states"], truth_collided, np.asarray(result.states), np.asarray(result.collided),
            game, header["kind"], pct, args.max_panels, loop)  # fmt: skip
    print(f"{header['kind']} models x {M} on {args.split} ({x0.shape[0]} states): collision % mean "
          f"{pct.mean():.2f} (per model min {pct.min():.2f}, max {pct.max():.2f}); ground truth "
          f"{report['ground_truth_collision_percent']:.2f}")  # fmt: skip
    mean = err.mean(axis=0)
    print("co-state MSE at current time (mean over models): " + "; ".join(
        f"player {i + 1}: d {mean[i, 0]:.4g}, v {mean[i, 1]:.4g}" for i in range(mean.shape[0])))  # fmt: skip
    print(f"closed loop: {first:.2f} s first call (incl. compile), {again:.3f} s after compile")
    if loop is not None:
        r = report["solver_in_the_loop"]
        print(f"solver in the loop: collision % {r['collision_percent']:.2f}; {r['re_solves_converged']} of "
              f"{r['re_solves']} re-solves converged; {r['seconds']:.1f} s")  # fmt: skip
    print(f"wrote {out / EVALUATION_FILE}, {out / FIGURE_FILE}")
    return 0


def _check_train_summary(model_path: Path, header: dict) -> None:
    """Refuse a checkpoint whose `train.json` beside it describes other models (another
    kind or run count: the checkpoint was replaced by hand, or the summary was)."""
    summary_path = model_path.parent / TRAIN_FILE
    if not summary_path.is_file():
        return
    try:
        summary = json.loads(summary_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise _usage(f"{summary_path}: not a JSON training summary ({e})") from None
    for key, saved in (("kind", header.get("kind")), ("runs", header.get("count"))):
        if isinstance(summary, dict) and key in summary and summary[key] != saved:
            raise _usage(
                f"--model {str(model_path)!r} holds {header.get('count')} {header.get('kind')!r} "
                f"models, but {summary_path} describes {summary.get('runs')} "
                f"{summary.get('kind')!r} ones: the two are not from one training"
            )


def _figure(path, truth_states, truth_collided, states, collided, game, kind, pct, max_panels, loop=None) -> None:
    """The paper's Fig. 4: test trajectories in `(d_1, d_2)` from the ground truth, from
    each model and (`loop`, an `MPCResult`) from the solver in the loop, collisions in red,
    the collision zone grey."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    lo, hi = (float(np.asarray(a)) for a in game.collision_zone())
    d_idx = [ps[0] for ps in game.player_states[:2]]
    panels = [("ground truth (BVP)", np.asarray(truth_states), np.asarray(truth_collided))]
    for m in range(min(states.shape[0], max_panels)):
        panels.append((f"{kind} model {m} ({pct[m]:.1f}% coll.)", states[m], collided[m]))
    if loop is not None:
        panels.append((f"solver in the loop ({float(loop.collision_percent):.1f}% coll.)",
                       np.asarray(loop.states), np.asarray(loop.collided)))  # fmt: skip
    cols = min(len(panels), 4 if len(panels) <= 8 else 7)
    rows = -(-len(panels) // cols)
    fig = Figure(figsize=(2.6 * cols, 2.6 * rows), dpi=110)
    for k, (title, s, c) in enumerate(panels):
        ax = fig.add_subplot(rows, cols, k + 1)
        ax.add_patch(Rectangle((lo, lo), hi - lo, hi - lo, facecolor="0.5", edgecolor="k", alpha=0.7, zorder=5))
        for j in np.flatnonzero(~c):
            ax.plot(s[j, :, d_idx[0]], s[j, :, d_idx[1]], color="tab:blue", lw=0.3, alpha=0.3)
        for j in np.flatnonzero(c):
            ax.plot(s[j, :, d_idx[0]], s[j, :, d_idx[1]], color="tab:red", lw=0.8, alpha=0.9)
        ax.set_title(f"{title}\n{int(c.sum())} collisions", fontsize=7)
        ax.set_xlim(15, 100)
        ax.set_ylim(15, 100)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=6)
        if k % cols == 0:
            ax.set_ylabel("d2 (m)", fontsize=7)
        if k // cols == rows - 1:
            ax.set_xlabel("d1 (m)", fontsize=7)
    fig.tight_layout()
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    _atomic_write(Path(path), buffer.getvalue())
