"""Wall-clock timing of blocking calls, and of one jitted planner call, after compilation."""

from __future__ import annotations

import time
from typing import Callable, Hashable, Iterable

import jax
import jax.numpy as jnp
import numpy as np

from dualguard import mppi


def time_interleaved(fns: dict[Hashable, Callable[[], object]], repeats: int,
                     warmup: int = 2) -> dict[Hashable, list[float]]:
    """Wall-clock seconds of each ``fn()`` (which must block), timed in turn round after
    round, so a drift in the machine's speed reaches every variant alike."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    out = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            out[name].append(time.perf_counter() - t0)
    return out


def time_call(fn: Callable[[], object], repeats: int, warmup: int = 2) -> list[float]:
    """Wall-clock seconds of ``fn()`` (which must block until its result is ready)."""
    return time_interleaved({"": fn}, repeats, warmup)[""]


def summarize_ms(seconds: Iterable[float]) -> dict:
    """``median_ms``, ``p90_ms``, ``min_ms`` and ``repeats`` of timings given in seconds."""
    ms = np.asarray(list(seconds)) * 1e3
    return {"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
            "min_ms": float(np.min(ms)), "repeats": int(ms.size)}


def plan_latency(config: mppi.MPPIConfig, guard, task, x0, repeats: int) -> dict:
    """:func:`summarize_ms` of one planner call for one car at ``x0 (nx,)`` as a car's
    controller makes it, after compilation (the first warm-up call compiles): the plan
    without ``record`` (a controller keeps no sample trajectories), from the call until
    ``u`` is read on the host (``mppi.jit_plan(..., control_to_host=True)``)."""
    config = config.with_(record=False)
    state = mppi.init(config, jax.random.PRNGKey(0))
    step = mppi.jit_plan(config, control_to_host=True)
    x0 = jnp.asarray(x0)
    return summarize_ms(time_call(lambda: np.asarray(step(state, x0, guard, task)[1]), repeats))
