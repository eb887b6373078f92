"""`nash_jax.solve` against the equilibria the paper's authors released (docs/BENCHMARKS.md,
"The authors' released equilibria").

    python benchmarks/authors_data.py PATH [PATH ...] [--max-states N]
        [--out benchmarks/results/authors_data.json]

PATH: `.mat` files or folders searched for them, e.g. the `Uncontrolled_intersection_
complete_information_game/validation_scripts/train_data/` folders of the public
repositories dayanbatuofu/PNO and dayanbatuofu/Value_Appro_Game (nothing of theirs is in
this repository). Each file is read with `nash_jax.data.load_reference_mat` and solved in
the variant its name says (SPEC.md, "The authors' released code and data"): the shared
penalty `b s(d_1, theta_1) s(d_2, theta_2)`; `data_train_<t1>_<t2>_500*.mat` (PNO):
`theta = (t1, t2)`, target speed 18; `data_train_<a|na>_<a|na>_500*.mat`
(Value_Appro_Game): theta 1 for `a`, 5 for `na`, each player's target speed its own
initial speed. Other files are skipped. Every state of a file is solved with `solve`'s
defaults.

Per file: the states on which nash_jax's `V_1 + V_2` is as good as theirs (within 0.1 %,
or lower), lower, higher (each listed); where both found the same equilibrium, the largest
relative difference of the values and of the co-states at t0; collisions of both
trajectories (SPEC.md's box, on each one's own grid); seconds.
"""

import argparse
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import nash_jax  # first: it sets up the CPU backend before JAX starts it
from nash_jax.data import collisions, load_reference_mat

import _results  # noqa: E402  (benchmarks/_results.py)
import _variants  # noqa: E402

_NAME = re.compile(r"data_train_(1|5|a|na)_(1|5|a|na)_500")
_THETA = {"1": 1.0, "5": 5.0, "a": 1.0, "na": 5.0}


def variant_of(path: Path) -> _variants.Variant | None:
    """The game variant of one of the authors' files, from its name, or `None`."""
    m = _NAME.match(path.name)
    if m is None:
        return None
    a, b = m.groups()
    own = a in ("a", "na")
    if own != (b in ("a", "na")):
        return None
    return _variants.Variant(
        path.name, dict(penalty="shared", theta=[_THETA[a], _THETA[b]]), own_speed=own
    )


def compare(path: Path, variant, max_states: int | None) -> dict[str, Any]:
    ref = load_reference_mat(path)
    n = ref.x0.shape[0] if max_states is None else min(max_states, ref.x0.shape[0])
    x0, t0 = ref.x0[:n], ref.t0[:n]
    if np.any(t0 != t0[0]):
        raise ValueError(f"{path}: trajectories start at different times")
    game = variant.game()
    start = time.perf_counter()
    eq = _variants.solve_variant(game, x0, variant.own_speed, t0=float(t0[0]))
    seconds = time.perf_counter() - start
    theirs = ref.values[:n, 0].sum(axis=1)
    ours = np.where(np.asarray(eq.converged), np.asarray(eq.values).sum(axis=1), np.inf)
    rel = _variants.excess(ours, theirs)
    same = np.abs(rel) <= _variants.AS_GOOD_RTOL
    lam_ref, lam = ref.costates[:n, 0], np.asarray(eq.costates)[:, 0]
    lam_rel = np.max(np.abs(lam - lam_ref), axis=(1, 2)) / np.maximum(
        np.max(np.abs(lam_ref), axis=(1, 2)), 1.0
    )
    worse = np.flatnonzero(rel > _variants.AS_GOOD_RTOL)
    lower = np.flatnonzero(rel < -_variants.AS_GOOD_RTOL)
    collide_ours = collisions(game, np.asarray(eq.states))
    collide_theirs = collisions(game, ref.states[:n])
    return {
        "file": str(path),
        "variant": variant.params | {"own_speed": variant.own_speed},
        "states": int(n),
        "converged": int(np.sum(np.isfinite(ours))),
        "as_good": int(np.sum(rel <= _variants.AS_GOOD_RTOL)),
        "as_good_rate": float(np.mean(rel <= _variants.AS_GOOD_RTOL)),
        "lower": int(lower.size),
        "largest_reduction": float(-rel[lower].min()) if lower.size else 0.0,
        "higher": [{"state": int(k), "x0": x0[k].tolist(), "ours": float(ours[k]),
                    "theirs": float(theirs[k])} for k in worse],  # fmt: skip
        "same_equilibrium": int(same.sum()),
        "same_max_value_rel_diff": float(np.max(np.abs(rel[same]))) if same.any() else None,
        "same_max_costate0_rel_diff": float(np.max(lam_rel[same])) if same.any() else None,
        "collisions_ours": int(collide_ours.sum()),
        "collisions_theirs": int(collide_theirs.sum()),
        "single_start": int(np.sum(np.asarray(eq.converged) & ~np.asarray(eq.confident))),
        "seconds": seconds,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("paths", nargs="+", type=Path)
    p.add_argument("--max-states", type=int, default=None, help="first N states of each file")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/authors_data.json"))
    args = p.parse_args()
    files = []
    for path in args.paths:
        files += sorted(path.rglob("*.mat")) if path.is_dir() else [path]
    rows = []
    head = (f"{'file':<36}{'states':>7}{'conv':>6}{'as good':>9}{'lower':>7}{'higher':>8}"
            f"{'same: dV':>10}{'dlam0':>9}{'coll. ours/theirs':>19}{'s':>7}")  # fmt: skip
    print(head)
    for path in files:
        variant = variant_of(path)
        if variant is None or path.stat().st_size == 0:
            print(f"skipped {path} (not one of the authors' intersection datasets)")
            continue
        r = compare(path, variant, args.max_states)
        rows.append(r)
        fmt = lambda v: "-" if v is None else f"{v:.1e}"  # noqa: E731
        print(f"{path.name:<36}{r['states']:>7}{r['converged']:>6}{r['as_good']:>9}{r['lower']:>7}"
              f"{len(r['higher']):>8}{fmt(r['same_max_value_rel_diff']):>10}"
              f"{fmt(r['same_max_costate0_rel_diff']):>9}"
              f"{str(r['collisions_ours']) + ' / ' + str(r['collisions_theirs']):>19}"
              f"{r['seconds']:>7.0f}", flush=True)  # fmt: skip
    total = sum(r["states"] for r in rows)
    good = sum(r["as_good"] for r in rows)
    print(f"as good as the authors (within {_variants.AS_GOOD_RTOL:.1%} or lower): {good} / {total}")
    _results.write_json(args.out, {
        "command": " ".join(["python", "benchmarks/authors_data.py", *sys.argv[1:]]),
        "machine": _results.machine(),
        "source": _results.source(),
        "as_good_rtol": _variants.AS_GOOD_RTOL,
        "files": rows,
        "as_good": good,
        "states": total,
    })  # fmt: skip


if __name__ == "__main__":
    main()
