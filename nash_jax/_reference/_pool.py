"""The per-state jobs of a reference solver, run in order or in a `spawn` process pool
(shared by the scipy oracles; plain Python, nothing from the JAX side)."""

import functools
import multiprocessing
from collections.abc import Callable, Sequence
from typing import Any


def _indexed(worker: Callable[[Any], Any], item: tuple[int, Any]) -> tuple[int, Any]:
    k, job = item
    return k, worker(job)


def map_jobs(
    worker: Callable[[Any], Any],
    jobs: Sequence[Any],
    processes: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> list[Any]:
    """`[worker(job) for job in jobs]`, in `processes` worker processes where `> 1`.

    **Arguments:**
    - `worker`: a module-level function (the pool pickles it by name).
    - `jobs`: its arguments, one per state.
    - `processes`: worker processes; `> 1` uses a `spawn` pool (call from under
      `if __name__ == "__main__":` in scripts).
    - `progress`: optional `progress(done, len(jobs))` after each job.

    **Returns:** the results in the order of `jobs`.
    """
    n = len(jobs)
    out: list[Any] = [None] * n
    if processes > 1 and n > 1:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(processes=min(processes, n)) as pool:
            items = pool.imap_unordered(functools.partial(_indexed, worker), list(enumerate(jobs)))
            for done, (k, r) in enumerate(items, 1):
                out[k] = r
                if progress is not None:
                    progress(done, n)
    else:
        for k, job in enumerate(jobs):
            out[k] = worker(job)
            if progress is not None:
                progress(k + 1, n)
    return out
