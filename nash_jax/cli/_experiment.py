"""`nash-jax experiment` and `nash-jax reproduce` (registered by `nash_jax.cli`).

    nash-jax experiment --data DIR --out DIR [--sizes 50,100,...] [--runs 20]
                        [--methods value,static,active] [--seed 0] [--max-epochs N]
    nash-jax reproduce [--quick] [--out DIR]

`reproduce` runs the whole pipeline: the dataset (`OUT/data`, the paper's four splits, or
small ones with `--quick`), the experiment (`OUT/experiment`: three methods, every size,
every run), and its report (`OUT/experiment/report`: Fig. 3a/3b/4 PNGs, RESULTS.md,
summary.json). Both commands resume where a killed run stopped.
"""

import argparse
import sys
import time
from pathlib import Path

QUICK = {
    "splits": {"train": 100, "acquisition": 150, "test": 100, "validation": 60},
    "shard_size": 64,
    "config": {"sizes": (20, 40, 60), "runs": 5, "max_epochs": 3000},
}
"""`reproduce --quick`: split sizes, shard size (small, so the test split's top-up round
for states whose equilibrium collides is small too) and experiment settings (small:
a quick first run of the whole pipeline, the README's first command; docs/RESULTS.md)."""


def _int_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    return values


def _word_list(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def register(sub) -> None:
    """Add `experiment` and `reproduce` to the `nash-jax` parser's subparsers `sub`."""
    from . import _positive_int

    e = sub.add_parser(
        "experiment",
        help="collision %% and co-state error against training size (value / static / active)",
        description="The paper's experiment (docs/RESULTS.md) on an existing dataset "
        "(`nash-jax data`); resumes from the last finished (method, size) unit.",
    )
    e.add_argument("--data", type=Path, required=True, help="dataset directory (nash-jax data)")
    e.add_argument("--out", type=Path, required=True, help="experiment directory")
    e.add_argument("--sizes", type=_int_list, default=(50, 100, 150, 200, 250, 300),
                   help="training sizes, comma-separated (default 50,...,300)")  # fmt: skip
    e.add_argument("--runs", type=_positive_int, default=20, help="runs per (method, size) (default 20)")
    e.add_argument("--methods", type=_word_list, default=("value", "static", "active"),
                   help="comma-separated subset of value,static,active")  # fmt: skip
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--max-epochs", type=_positive_int, default=10000)
    e.add_argument("--no-solver-in-the-loop", action="store_true",
                   help="skip the receding-horizon Nash control row (the game re-solved every period)")  # fmt: skip
    e.set_defaults(handler=_experiment)

    r = sub.add_parser(
        "reproduce",
        help="the whole pipeline: data, three methods, evaluation, figures, report",
        description="Build the dataset, run the experiment and write its report under "
        "--out. --quick uses small splits and sizes.",
    )
    r.add_argument("--quick", action="store_true", help="small sizes (the README's first command)")
    r.add_argument("--out", type=Path, default=None, help="output directory (default runs/reproduce[-quick])")
    r.add_argument("--seed", type=int, default=0)
    r.set_defaults(handler=_reproduce)


def _log(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", flush=True)


def _run(out: Path, data: Path, config) -> int:
    import nash_jax
    from ..paper._experiment import run_experiment
    from . import _UsageError

    try:
        summary = run_experiment(out, data, nash_jax.intersection(), config, log=_log)
    except (ValueError, FileNotFoundError) as e:
        raise _UsageError(str(e)) from None
    report = out / "report"
    print((report / "RESULTS.md").read_text())
    print(f"figures: {report / 'fig3a_collisions.png'}, {report / 'fig3b_costate_error.png'}, "
          f"{report / 'fig4_trajectories.png'}; numbers: {report / 'summary.json'}")  # fmt: skip
    del summary
    return 0


def _experiment(args) -> int:
    from ..paper._experiment import ExperimentConfig
    from . import _UsageError

    try:
        config = ExperimentConfig(sizes=args.sizes, runs=args.runs, methods=args.methods, seed=args.seed,
                                  max_epochs=args.max_epochs, solver_in_the_loop=not args.no_solver_in_the_loop)  # fmt: skip
    except ValueError as e:
        raise _UsageError(str(e)) from None
    return _run(args.out, args.data, config)


def _reproduce(args) -> int:
    import nash_jax
    from .. import data as data_api
    from ..paper._experiment import ExperimentConfig

    out = args.out or Path("runs/reproduce-quick" if args.quick else "runs/reproduce")
    start = time.perf_counter()
    splits = data_api.paper_splits()
    if args.quick:
        splits = tuple(
            data_api.SplitSpec(s.name, QUICK["splits"][s.name], s.seed, s.reject_collisions, s.fill) for s in splits
        )
        config = ExperimentConfig(seed=args.seed, **QUICK["config"])
    else:
        config = ExperimentConfig(seed=args.seed)
    _log(f"reproduce{' --quick' if args.quick else ''}: data -> {out / 'data'} "
         f"({', '.join(f'{s.name} {s.size}' for s in splits)})")  # fmt: skip

    def progress(entry: dict) -> None:
        _log(f"  data: {entry['split']} shard {entry['shard']}: {entry['count']} states "
             f"({entry['failed']} not converged, {entry['collided']} colliding)")  # fmt: skip

    shard_size = QUICK["shard_size"] if args.quick else 256
    nash_jax.generate_dataset(out / "data", nash_jax.intersection(), splits, shard_size=shard_size, progress=progress)
    _log(f"data ready ({time.perf_counter() - start:.0f} s)")
    code = _run(out / "experiment", out / "data", config)
    _log(f"reproduce: done in {time.perf_counter() - start:.0f} s")
    return code


if __name__ == "__main__":
    from . import main

    sys.exit(main(["reproduce", *sys.argv[1:]]))
