"""Timing shared by the benchmark scripts (run as `python benchmarks/<name>.py`, which puts
this folder on `sys.path`)."""

import time

import jax
import numpy as np


def timed(fn, repeats: int) -> tuple[float, float, float]:
    """`(first, median, min)` wall seconds of `fn()` (its result blocked on): the first
    call (compilation included), then the median and minimum of `repeats` further calls."""
    t = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return first, float(np.median(times)), float(np.min(times))
