"""The `nash-jax` command line: `solve` a batch of intersection games, `plot` the result.

    nash-jax solve --n 100 --seed 0 --out eq.npz [--t0 0.0] [--batch-size 512]
    nash-jax plot eq.npz [--out fig.png] [--color-by first|guess]
    nash-jax plot --dataset DIR --out OUT_DIR_OR_PNG [--grid 15] [--split train]
    nash-jax data --out DIR [...];  nash-jax data inspect DIR

`main(argv)` returns the exit code: 0 on success, 2 for bad input, an unreadable input or
an unwritable output (a clear message on stderr; outputs are checked writable before any
work starts). Failed (unconverged) states are data, not errors: `solve` lists every one of them
and still exits 0.
"""

import argparse
import importlib
import json
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..games._catalogue import CATALOGUE, GAME_CLASSES, catalogue_game, game_from_metadata

EXIT_OK = 0
EXIT_USAGE = 2


_EXTENSIONS = ("nash_jax.cli._learn", "nash_jax.cli._experiment")
"""Modules adding subcommands: each has `register(subparsers)`, which adds its parsers and
sets `handler=` (a function `(args) -> exit code`) as each parser's default."""


class _UsageError(Exception):
    """Bad input found after parsing; reported as `nash-jax: error: ...`, exit code 2."""


def _integer(text: str, minimum: int) -> int:
    """An integer from `text`, `>= minimum`."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {value}")
    return value


def _positive_int(text: str) -> int:
    return _integer(text, 1)


def _nonnegative_int(text: str) -> int:
    return _integer(text, 0)


def _fraction(text: str) -> float:
    """A number in (0, 1) from `text`."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text!r}") from None
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"must lie in (0, 1), got {value}")
    return value


def writable_directory(path: Path, flag: str) -> Path:
    """`path` as an output directory, created if missing and checked writable (a probe
    file is created and removed), before any work; `_UsageError` naming `flag` if it is
    a file or cannot be written."""
    if path.exists() and not path.is_dir():
        raise _UsageError(f"{flag} {str(path)!r} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".nash-jax-probe.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise _UsageError(f"{flag} {str(path)!r}: cannot write there ({e.strerror or e})") from None
    return path


def writable_file(path: Path, flag: str) -> Path:
    """`path` as an output file (replaced if it exists): its directory created if missing
    and checked writable before any work; `_UsageError` naming `flag` otherwise."""
    if path.is_dir():
        raise _UsageError(f"{flag} {str(path)!r} is a directory")
    writable_directory(path.parent, flag)
    return path


def _grid_points(text: str) -> int:
    value = _positive_int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f"must be >= 2, got {value}")
    return value


def _number(text: str, *, minimum: float | None = None, strict: bool = False) -> float:
    """A finite float from `text`, `>= minimum` (`> minimum` when `strict`)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not np.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        raise argparse.ArgumentTypeError(f"must be a finite number {'>' if strict else '>='} {minimum:g}, got {text!r}")
    return value


def _finite_float(text: str) -> float:
    return _number(text)


def _positive_float(text: str) -> float:
    return _number(text, minimum=0.0, strict=True)


def _nonnegative_float(text: str) -> float:
    return _number(text, minimum=0.0)


_IMPROVEMENT_HELP = (
    "after the search, start every solved state from the equilibria of its K nearest states "
    "and keep the lowest (SolverOptions.improvement_neighbours; default 0: off; docs/SOLVER.md)"
)


def _parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="nash-jax",
        description="Open-loop Nash equilibria of the two-player uncontrolled-intersection "
        "game of the paper's case study, solved in batches with JAX.",
    )
    parser.add_argument("--version", action="version", version=f"nash_jax {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    s = sub.add_parser(
        "solve",
        help="solve N Latin-hypercube initial states of a game's box and save the equilibria",
        description="Draw N Latin-hypercube initial states from the game's initial-state "
        "box (the intersection's X0: d_i in [15, 20] m, v_i in [18, 25] m/s), solve each "
        "with nash_jax.solve from the game's default guesses, and write the equilibria to "
        "an .npz file.",
    )
    s.add_argument("--game", choices=tuple(CATALOGUE), default="intersection",
                   help="the catalogue game to solve, in its default variant, on its default "
                   "box of initial states (docs/GAMES.md; default intersection, the paper's)")  # fmt: skip
    s.add_argument("--n", type=_positive_int, required=True, help="number of initial states")
    s.add_argument("--seed", type=_nonnegative_int, default=0, help="Latin-hypercube seed (default 0)")
    s.add_argument("--out", type=Path, required=True, help="output .npz file")
    s.add_argument("--t0", type=_finite_float, default=0.0,
                   help="initial time in [0, T) (default 0.0)")  # fmt: skip
    s.add_argument("--batch-size", type=_positive_int, default=512,
                   help="`batch_size` of nash_jax.solve: the size of one compiled batch "
                   "(default 512)")  # fmt: skip
    s.add_argument("--improvement-neighbours", type=_nonnegative_int, default=0, metavar="K",
                   help=_IMPROVEMENT_HELP)
    s.add_argument("--plot", action="store_true",
                   help="also draw the trajectories to the --out path with .png")  # fmt: skip
    s.add_argument("--no-progress", action="store_true", help="no progress bar")

    p = sub.add_parser(
        "plot",
        help="draw saved trajectories in the (d1, d2) plane, or the paper's Fig. 2 from a dataset",
        description="`nash-jax plot FILE.npz`: draw the converged trajectories of an .npz "
        "written by `nash-jax solve` in the (d1, d2) plane, with the collision zone as a "
        "grey square (the paper's Fig. 2a). `nash-jax plot --dataset DIR --out OUT`: the "
        "paper's Fig. 2 panels (a)-(f) from a dataset: trajectories and co-states of a "
        "split, and player 1's value and q_1 on two slices, solved on a grid once and "
        "cached in OUT.",
    )
    p.add_argument("path", type=Path, nargs="?", default=None,
                   help=".npz file written by `nash-jax solve`")  # fmt: skip
    p.add_argument("--out", type=Path, default=None,
                   help="output PNG (default: the .npz path with .png); with --dataset a "
                   "directory (fig2.png, fig2a-f.png, the slice cache) or a .png")  # fmt: skip
    p.add_argument("--color-by", choices=("first", "guess"), default="first",
                   help="colour by which player clears the zone first (default) or by "
                   "the winning initial guess")  # fmt: skip
    p.add_argument("--dataset", type=Path, default=None,
                   help="dataset directory (nash-jax data): draw the paper's Fig. 2")  # fmt: skip
    p.add_argument("--grid", type=_grid_points, default=None,
                   help="with --dataset: points per slice axis, 2 * grid^2 solves "
                   "(default 15: 450 states)")  # fmt: skip
    p.add_argument("--split", default="train",
                   help="with --dataset: the split drawn in panels (a), (b) (default train)")  # fmt: skip
    p.add_argument("--trajectories", type=_positive_int, default=40,
                   help="with --dataset: trajectories drawn in (a), (b) (default 40)")  # fmt: skip
    p.add_argument("--no-progress", action="store_true",
                   help="with --dataset: no progress bar for the slice solves")  # fmt: skip
    d = sub.add_parser(
        "data",
        help="build an equilibrium dataset (the paper's splits), or `data inspect DIR`",
        description="`nash-jax data --out DIR`: solve the paper's four splits (train 1573, "
        "acquisition 1000, test 575 collision-free, validation 400; docs/DATASETS.md) and "
        "store them as hashed shards plus a manifest; rerunning the same command resumes. "
        "`nash-jax data inspect DIR`: check a dataset and print its counts.",
    )
    d.add_argument("words", nargs="*", metavar="inspect DIR",
                   help="`inspect DIR` to check and summarise an existing dataset")  # fmt: skip
    d.add_argument("--out", type=Path, default=None, help="dataset directory to build")
    d.add_argument("--game", choices=tuple(CATALOGUE), default="intersection",
                   help="the catalogue game, in its default variant (default intersection; "
                   "the test split rejects collisions, so a game without a collision test "
                   "needs --split without test)")  # fmt: skip
    d.add_argument("--split", choices=("train", "acquisition", "test", "validation"),
                   action="append", default=None,
                   help="build only this split (repeatable; default all four)")  # fmt: skip
    d.add_argument("--n", type=_positive_int, default=None,
                   help="size of every selected split (default the paper's)")  # fmt: skip
    d.add_argument("--seed", type=_nonnegative_int, default=None,
                   help="seed of every selected split (default its own, PAPER_SEEDS)")  # fmt: skip
    d.add_argument("--shard-size", type=_positive_int, default=256,
                   help="states per shard (default 256)")  # fmt: skip
    d.add_argument("--batch-size", type=_positive_int, default=512,
                   help="`batch_size` of nash_jax.solve (default 512)")  # fmt: skip
    d.add_argument("--cold-fraction", type=_fraction, default=None,
                   help="solve each shard in two stages: this fraction of its states with the "
                   "cold search, the others warm-started from the nearest of them "
                   "(SolverOptions.cold_fraction; default: all cold; docs/SOLVER.md)")  # fmt: skip
    d.add_argument("--improvement-neighbours", type=_nonnegative_int, default=0, metavar="K",
                   help=_IMPROVEMENT_HELP)
    d.add_argument("--no-progress", action="store_true", help="no progress bar")
    for module in _EXTENSIONS:
        importlib.import_module(module).register(sub)
    return parser


class _Progress:
    """`progress(done, total)` callback for `nash_jax.solve`, shown as a tqdm bar in states
    (solved, rate, ETA), plus the time to the first report, which includes the JIT compile.

    `solve` reports in its own units (lanes, i.e. state x guess pairs, or states); the bar
    shows the fraction `done / total` of the `n_states` states.
    """

    def __init__(self, n_states: int, enabled: bool):
        from tqdm.auto import tqdm

        self.n_states = n_states
        self.start = time.perf_counter()
        self.report_seconds: list[float] = []  # since `start`, at each report
        self.states = 0  # states shown as done (tqdm keeps no count while disabled)
        self.bar = tqdm(total=n_states, unit="state", desc="solve", disable=not enabled,
                        file=sys.stderr, dynamic_ncols=True)  # fmt: skip

    @property
    def first_seconds(self) -> float | None:
        """Seconds from the start to the first report (compile + first round), if any."""
        return self.report_seconds[0] if self.report_seconds else None

    def __call__(self, done: int, total: int) -> None:
        self.report_seconds.append(time.perf_counter() - self.start)
        if len(self.report_seconds) == 1:
            self.bar.write(
                f"first progress report after {self.report_seconds[0]:.1f} s "
                "(includes JIT compilation)",
                file=sys.stderr,
            )
        states = self.n_states if total <= 0 else min(self.n_states, self.n_states * done // total)
        self._advance(states)

    def _advance(self, states: int) -> None:
        if states > self.states:
            self.bar.update(states - self.states)
            self.states = states

    def finish(self) -> None:
        """Fill the bar: `solve` has returned all states."""
        self._advance(self.n_states)

    def close(self) -> None:
        self.bar.close()


def _solve(args: argparse.Namespace) -> int:
    import nash_jax

    if args.out.suffix != ".npz":
        raise _UsageError(f"--out must name an .npz file, got {str(args.out)!r}")
    if args.out.exists() and args.out.is_dir():
        raise _UsageError(f"--out {str(args.out)!r} is a directory")
    game = catalogue_game(args.game)
    T = float(game.horizon)
    if not 0.0 <= args.t0 < T:
        raise _UsageError(f"--t0 must lie in [0, T) = [0, {T:g}), got {args.t0:g}")
    writable_file(args.out, "--out")
    if args.plot:
        writable_file(args.out.with_suffix(".png"), "--out")
    options = nash_jax.SolverOptions(improvement_neighbours=args.improvement_neighbours)
    tiers = game.guess_controls()
    guesses = np.concatenate([np.asarray(t) for t in tiers])
    x0 = nash_jax.latin_hypercube(game, args.n, seed=args.seed)
    print(
        f"nash-jax solve: {args.game}, {args.n} Latin-hypercube states of its box (seed {args.seed}), "
        f"t0 = {args.t0:g}, {guesses.shape[0]} guesses, batch_size {args.batch_size}",
        file=sys.stderr,
    )

    progress = _Progress(args.n, enabled=not args.no_progress)
    try:
        eq = nash_jax.solve(game, x0, args.t0, guesses=tiers, options=options,
                            batch_size=args.batch_size, progress=progress)  # fmt: skip
        progress.finish()
    finally:
        progress.close()
    wall = time.perf_counter() - progress.start

    from .._io import save_equilibria

    extra = {
        "n": args.n,
        "t0": args.t0,
        "batch_size": args.batch_size,
        "wall_time_s": wall,
        "first_report_s": progress.first_seconds,
        "command": ["nash-jax", *args.argv],
        "catalogue_name": args.game,
    }
    save_equilibria(args.out, eq, game, options, args.seed, guesses=guesses, extra=extra)
    _print_summary(eq, wall, progress.first_seconds, args.out)
    if args.plot:
        _draw(eq, args.out.with_suffix(".png"), game=game, guesses=guesses)
    return EXIT_OK


def _draw(eq, out: Path, *, game=None, zone=None, color_by: str = "first", guesses=None) -> None:
    """Draw `eq` to `out` and say so: the two-player intersection (a `game` of that
    class, or a saved file's collision `zone`) in the `(d_1, d_2)` plane (the paper's
    Fig. 2a), any other `game` against time (`nash_jax._plot_game`)."""
    from .._plot_game import plot_game_trajectories
    from ..games._intersection import IntersectionGame
    from ..paper._plot import plot_trajectories

    converged = np.asarray(eq.converged, dtype=bool)
    drawn = (f"drew {int(converged.sum())} of {converged.size} trajectories "
             f"({int((~converged).sum())} unconverged excluded)")  # fmt: skip
    if game is None or (isinstance(game, IntersectionGame) and game.n_players == 2):
        if zone is None:
            zone = tuple(float(a) for a in game.collision_zone())
        plot_trajectories(eq, zone, out, color_by=color_by, guesses=guesses)
        print(f"{drawn}; collision zone [{zone[0]:g}, {zone[1]:g}]^2; wrote {out}")
    else:
        plot_game_trajectories(eq, game, out)
        print(f"{drawn} against time; wrote {out}")


def search_summary(eq) -> str:
    """Three lines on how the search went: converged states found by a single start (not
    `confident`), distinct equilibria per state, every start's `GuessStatus`, and the
    grid: states whose values' grid error is above `DISCRETISATION_RTOL`, and how many
    states' solutions are on each RK4 grid (`Equilibria.steps_per_segment`)."""
    from .._equilibria import GuessStatus
    from .._solver._solve import DISCRETISATION_RTOL

    converged = np.asarray(eq.converged, dtype=bool)
    doubtful = int(np.sum(converged & ~np.asarray(eq.confident, dtype=bool)))
    distinct = np.asarray(eq.distinct)[converged]
    status = np.asarray(eq.guess_status).reshape(-1)
    counts = ", ".join(
        f"{s.name.lower()} {int(np.sum(status == s))}" for s in GuessStatus if s != GuessStatus.NOT_RUN
    )
    mean = f"{distinct.mean():.2f}" if distinct.size else "n/a"
    error = np.asarray(eq.discretisation_error)[converged]
    coarse = int(np.sum(error > DISCRETISATION_RTOL))
    steps = np.asarray(eq.steps_per_segment)[converged]
    grid = f"RK4 grid error of the values above {DISCRETISATION_RTOL:g}: {coarse}"
    if error.size and np.any(np.isfinite(error)):
        grid += f" (largest {np.nanmax(error):.1e})"
    if steps.size:
        grid += f"; RK4 steps per segment {', '.join(f'{k}: {int(np.sum(steps == k))}' for k in np.unique(steps))}"
    if coarse:
        grid += (
            "; still too coarse after SolverOptions.max_refinements doublings: raise it or "
            "SolverOptions.steps_per_segment"
        )
    return (
        f"single-start (not confident): {doubtful}; distinct equilibria per converged state: "
        f"mean {mean}, max {int(distinct.max()) if distinct.size else 0}\n"
        f"starts: {counts} (not run {int(np.sum(status == GuessStatus.NOT_RUN))})\n"
        f"{grid}"
    )


def _print_summary(eq, wall: float, first: float | None, out: Path) -> None:
    converged = np.asarray(eq.converged, dtype=bool)
    x0 = np.asarray(eq.x0)
    total = np.asarray(eq.values).sum(axis=1)
    n, n_ok = converged.size, int(converged.sum())
    print(f"converged: {n_ok} / {n}")
    print(f"failures:  {n - n_ok}")
    for k in np.flatnonzero(~converged):
        state = ", ".join(f"{a:.4f}" for a in x0[k])
        print(f"  state {k}: x0 = ({state}), residual {float(eq.residual[k]):.2e}")
    print(search_summary(eq))
    if n_ok:
        print(f"mean V1+V2 over converged states: {float(total[converged].mean()):.4f}")
    else:
        print("mean V1+V2 over converged states: n/a (none converged)")
    line = f"wall time: {wall:.1f} s ({n / wall:.2f} states/s including compilation"
    if first is not None:
        line += f"; first progress report after {first:.1f} s"
    print(line + ")")
    print(f"wrote {out}")


def _plot(args: argparse.Namespace) -> int:
    from .._io import collision_zone_from_metadata, load_equilibria

    if args.dataset is not None:
        return _plot_dataset(args)
    if args.path is None:
        raise _UsageError("give an .npz file written by `nash-jax solve`, or --dataset DIR")
    if args.grid is not None:
        raise _UsageError("--grid needs --dataset DIR")
    try:
        eq, metadata = load_equilibria(args.path)
    except (FileNotFoundError, ValueError, json.JSONDecodeError) as e:
        raise _UsageError(str(e)) from None
    out = args.out if args.out is not None else args.path.with_suffix(".png")
    if out.suffix.lower() != ".png":
        raise _UsageError(f"--out must name a .png file, got {str(out)!r}")
    writable_file(out, "--out")
    game_meta = metadata.get("game", {})
    try:
        if game_meta.get("class") in GAME_CLASSES and game_meta.get("class") != "IntersectionGame":
            _draw(eq, out, game=game_from_metadata(game_meta), color_by=args.color_by)
        else:
            _draw(eq, out, zone=collision_zone_from_metadata(metadata), color_by=args.color_by,
                  guesses=metadata.get("guesses"))  # fmt: skip
    except ValueError as e:
        raise _UsageError(f"{args.path}: {e}") from None
    return EXIT_OK


def _plot_dataset(args: argparse.Namespace) -> int:
    """`nash-jax plot --dataset DIR --out OUT`: the paper's Fig. 2 (nash_jax.paper._figures)."""
    import nash_jax

    from ..paper import _figures

    if args.path is not None:
        raise _UsageError("give either an .npz file or --dataset DIR, not both")
    if args.out is None:
        raise _UsageError("--out (a directory or a .png) is required with --dataset")
    if args.out.suffix and args.out.suffix.lower() != ".png":
        raise _UsageError(f"--out must be a directory or a .png file, got {str(args.out)!r}")
    grid = _figures.DEFAULT_GRID if args.grid is None else args.grid
    try:
        ds = nash_jax.load_dataset(args.dataset)
        game = ds.game()
        if game.n_players != 2:
            raise ValueError(f"Fig. 2 needs the two-player game, {args.dataset} has {game.n_players} players")
    except (ValueError, FileNotFoundError) as e:
        raise _UsageError(str(e)) from None
    if args.split not in ds.splits:
        raise _UsageError(f"no split {args.split!r} in {args.dataset} (splits: {', '.join(ds.splits)})")
    if args.out.suffix:
        writable_file(args.out, "--out")
    else:
        writable_directory(args.out, "--out")
    n = 2 * grid * grid
    print(f"nash-jax plot: Fig. 2 of {args.dataset} (split {args.split}); slices "
          f"{grid} x {grid} x 2 = {n} states", file=sys.stderr)  # fmt: skip
    progress = _Progress(n, enabled=not args.no_progress)
    start = time.perf_counter()
    try:
        summary = _figures.plot_figure2(ds, args.out, grid=grid, split=args.split,
                                        trajectories=args.trajectories, progress=progress)  # fmt: skip
        progress.finish()
    except ValueError as e:
        raise _UsageError(str(e)) from None
    finally:
        progress.close()
    wall = time.perf_counter() - start
    how = "read from the cache" if summary["from_cache"] else "solved"
    print(f"slices: {summary['converged']} of {summary['solved']} states converged ({how}, "
          f"{summary['cache']})")  # fmt: skip
    for name, label in (("dd", "(d1, d2) at t0 = 0"), ("dt", "(d1, t) at d2 = 17.5")):
        r = summary[name]
        print(f"  {label}: V1 in [{r['V1_min']:.4g}, {r['V1_max']:.4g}]; q1 > 0 (player 1 "
              f"yields) {100 * r['q1>0']:.0f} %, q1 < 0 (pushed forward) {100 * r['q1<0']:.0f} %, "
              f"q1 = 0 {100 * r['q1=0']:.0f} %")  # fmt: skip
    print(f"drew {summary['trajectories']} trajectories of {args.split}; wrote "
          f"{', '.join(summary['files'])} in {wall:.1f} s")  # fmt: skip
    return EXIT_OK


def _data(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    import nash_jax
    from nash_jax.data import _dataset

    if args.words:
        if len(args.words) != 2 or args.words[0] != "inspect":
            raise _UsageError(f"expected `data inspect DIR` or `data --out DIR`, got {args.words}")
        return _data_inspect(Path(args.words[1]))
    if args.out is None:
        raise _UsageError("--out DIR is required to build a dataset")
    writable_directory(args.out, "--out")
    splits = _dataset.paper_splits()
    if args.split:
        splits = tuple(s for s in splits if s.name in args.split)
    if args.n is not None or args.seed is not None:
        splits = tuple(
            _dataset.SplitSpec(
                s.name, args.n or s.size, s.seed if args.seed is None else args.seed,
                s.reject_collisions, s.fill,
            )
            for s in splits
        )  # fmt: skip
    total = sum(s.size for s in splits)
    print(f"nash-jax data: {args.game}: {', '.join(f'{s.name} {s.size} (seed {s.seed})' for s in splits)} "
          f"-> {args.out}", flush=True)  # fmt: skip
    bar = tqdm(total=total, unit="state", desc="data", disable=args.no_progress,
               file=sys.stderr, dynamic_ncols=True)  # fmt: skip
    counts = {"solved": 0, "failed": 0, "collided": 0}
    start = time.perf_counter()

    def progress(entry: dict) -> None:
        counts["solved"] += entry["count"]
        counts["failed"] += entry["failed"]
        counts["collided"] += entry["collided"]
        bar.set_postfix(failed=counts["failed"], collided=counts["collided"], refresh=False)
        # candidates beyond a split's size (test-split top-ups) may overfill the bar's total
        bar.update(min(entry["count"], bar.total - bar.n))

    try:
        manifest = nash_jax.generate_dataset(
            args.out, catalogue_game(args.game), splits, batch_size=args.batch_size,
            shard_size=args.shard_size, progress=progress,
            options=nash_jax.SolverOptions(
                cold_fraction=args.cold_fraction, improvement_neighbours=args.improvement_neighbours
            ),
        )  # fmt: skip
    except ValueError as e:
        raise _UsageError(str(e)) from None
    finally:
        bar.close()
    wall = time.perf_counter() - start
    print(f"wall time: {wall:.1f} s for {counts['solved']} solved candidate states "
          f"({counts['solved'] / wall:.2f} states/s, resumed shards included)")  # fmt: skip
    _print_manifest_summary(manifest)
    return EXIT_OK


def _print_manifest_summary(manifest: dict) -> None:
    print(f"{'split':<12}{'requested':>10}{'kept':>7}{'failed':>8}{'collided':>10}"
          f"{'surplus':>9}{'failure %':>11}")  # fmt: skip
    for name, r in manifest["splits"].items():
        rate = 100.0 * r["failed"] / max(r["candidates"], 1)
        print(f"{name:<12}{r['requested']:>10}{r['kept']:>7}{r['failed']:>8}"
              f"{r['collided']:>10}{r['surplus']:>9}{rate:>10.2f}%")  # fmt: skip
        for x0 in r["failed_x0"]:
            print(f"  not converged: x0 = {x0}")


def _data_inspect(path: Path) -> int:
    import nash_jax
    from nash_jax.data import _dataset

    try:
        ds = nash_jax.load_dataset(path)  # verifies every shard's hash and the counts
        manifest = _dataset._read_manifest(path)
    except (ValueError, FileNotFoundError) as e:
        raise _UsageError(str(e)) from None
    print(f"{path}: dataset {manifest['format']}, every shard's SHA-256 verified")
    _print_manifest_summary(manifest)
    _print_structure_summary(ds)
    return EXIT_OK


def _print_structure_summary(ds) -> None:
    """Per split and over all kept states: how well the structure `y` reconstructs the
    co-states and controls, and the interaction types; from the stored structure arrays,
    or fitted now where the shards have none (format 1)."""
    from nash_jax.data import _structure

    from ..games._intersection import IntersectionGame

    try:
        game = ds.game()
    except ValueError as e:
        print(f"co-state structure: not available ({e})")
        return
    if not isinstance(game, IntersectionGame):
        print(f"co-state structure: none (a {type(game).__name__} dataset; the structure is "
              "the intersection game's)")  # fmt: skip
        return
    stored = ds.has_structure
    where = "stored in the shards" if stored else "fitted now: the shards do not store it"
    print(f"co-state structure y_i = (lambda_i[v_i](T), t_in_i, t_out_i, q_i) ({where}):")
    print(f"{'split':<12}{'states':>7}{'rel. err lambda_v':>19}{'u within 0.2 (T0)':>19}"
          f"{'(all grid)':>12}")  # fmt: skip
    rows = {}
    for name, split in ds.splits.items():
        if not split or len(split["x0"]) == 0:
            continue
        start = time.perf_counter()
        fit = _structure.split_structure(split, game)
        index = np.asarray(split["grid_index"])
        ok = fit.control_error <= 0.2  # (N, K, P)
        rows[name] = {
            "relative": fit.relative_error.ravel(),
            "t0": np.all(np.take_along_axis(ok, index[:, :, None], axis=1), axis=-1).ravel(),
            "grid": np.all(ok, axis=-1).ravel(),
            "types": (split["interaction_type"] if stored else fit.interaction_types())
            if game.n_players == 2 else None,
            "seconds": time.perf_counter() - start,
            "n": len(split["x0"]),
        }
    if len(rows) > 1:
        rows["all"] = {
            key: np.concatenate([r[key] for r in rows.values()])
            for key in ("relative", "t0", "grid")
        }
        rows["all"]["types"] = None if game.n_players != 2 else np.concatenate(
            [r["types"] for k, r in rows.items() if k != "all"]
        )
        rows["all"]["n"] = sum(r["n"] for k, r in rows.items() if k != "all")
    for name, r in rows.items():
        took = f"   (fitted in {r['seconds']:.1f} s)" if not stored and "seconds" in r else ""
        print(f"{name:<12}{r['n']:>7}{100 * np.median(r['relative']):>18.2f}%"
              f"{100 * np.mean(r['t0']):>18.2f}%{100 * np.mean(r['grid']):>11.2f}%{took}")  # fmt: skip
    print("  rel. err: median over (trajectory, player) of ||lambda_v(y) - lambda_v||_2 / "
          "||lambda_v||_2 over the trajectory's grid; u within 0.2: fraction of the T0 "
          "samples (and of all grid points) where every player's control from y is within "
          "0.2 m/s^2 of the BVP control")
    if game.n_players != 2:
        return
    names = _structure.INTERACTION_NAMES
    print("interaction types: " + "; ".join(f"{k}: {v}" for k, v in names.items()))
    print(f"{'split':<12}" + "".join(f"{k:>7}" for k in names))
    for name, r in rows.items():
        print(f"{name:<12}" + "".join(f"{int(np.sum(r['types'] == k)):>7}" for k in names))


def main(argv: Sequence[str] | None = None) -> int:
    """Run the `nash-jax` command line.

    **Arguments:**
    - `argv`: the arguments after the program name; default `sys.argv[1:]`.

    **Returns:** the exit code: 0 on success, 2 for bad input, an unreadable input or an
    unwritable output (the message on stderr; docs/CLI.md, "Exit codes").
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    try:
        args = parser.parse_args(argv)
        args.argv = argv
    except SystemExit as e:  # argparse has printed usage and the error (or --help)
        return int(e.code) if isinstance(e.code, int) else EXIT_USAGE
    from .._solver._compilation_cache import enable_compilation_cache

    enable_compilation_cache()  # before anything compiles (docs/CLI.md, "Compilation cache")
    try:
        if args.command == "solve":
            return _solve(args)
        if args.command == "data":
            return _data(args)
        if args.command == "plot":
            return _plot(args)
        return args.handler(args)
    except (_UsageError, ValueError, OSError) as e:
        # every expected failure: bad input found after parsing (`_UsageError`), input the
        # library refuses (`ValueError`: the functions name the argument and what is
        # accepted), a file that cannot be read or written (`OSError`)
        print(f"nash-jax {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
