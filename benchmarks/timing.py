"""The benchmarks' one timing helper: a first call (compilation included), then warm
calls, each waited for with `jax.block_until_ready`."""

from __future__ import annotations

import time

import numpy as np


def timed(call, repeats: int) -> dict:
    """Time `call()` once cold and `repeats` times warm.

    Returns `first_call_s`, `warm_s` (each warm call), `warm_min_s`, `warm_median_s` and
    `out` (the last call's result)."""
    import jax

    if not (isinstance(repeats, int) and repeats >= 1):
        raise ValueError(f"repeats must be an integer >= 1, got {repeats!r}")
    t = time.perf_counter()
    out = jax.block_until_ready(call())
    first = time.perf_counter() - t
    warm = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(call())
        warm.append(time.perf_counter() - t)
    return {
        "first_call_s": first,
        "warm_s": warm,
        "warm_min_s": min(warm),
        "warm_median_s": float(np.median(warm)),
        "out": out,
    }
