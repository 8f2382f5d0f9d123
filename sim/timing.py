"""Wall-clock timing of blocking calls, and of planners called as a car's controller
calls them, after compilation."""

from __future__ import annotations

import functools
import time
from typing import Callable, Hashable, Iterable

import jax
import jax.numpy as jnp
import numpy as np

from dualguard import mppi, placement
from dualguard.controller import Controller


# The default burst of `bench planner` and plan_latencies: timed calls of one variant in a
# row (after one untimed call) in each of time_interleaved's turns. A car's controller
# calls one executable step after step; a call right after another executable's call
# cost 0.1-0.17 ms more on one H100 host, even a jitted no-op's, and 0.01-0.03 ms on
# another (docs/benchmarks.md, "Switching executables at every call", "Bursts on a GPU").
BURST = 10


def time_interleaved(fns: dict[Hashable, Callable[[], object]], repeats: int,
                     warmup: int = 2, burst: int = 1) -> dict[Hashable, list[float]]:
    """Wall-clock seconds of ``repeats`` calls of each ``fn()`` (which must block), timed in
    turn round after round, so a drift in the machine's speed reaches every variant alike.

    With ``burst > 1`` each turn makes one untimed call of a variant, then times ``burst``
    calls of it in a row (the last turn fewer, to reach ``repeats``); with ``burst=1`` (no
    untimed call) every timed call follows another variant's.
    """
    if burst < 1:
        raise ValueError(f"burst must be at least 1, got {burst}")
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    out = {name: [] for name in fns}
    for start in range(0, repeats, burst):
        for name, fn in fns.items():
            if burst > 1:
                fn()
            for _ in range(min(burst, repeats - start)):
                t0 = time.perf_counter()
                fn()
                out[name].append(time.perf_counter() - t0)
    return out


def summarize_ms(seconds: Iterable[float]) -> dict:
    """``median_ms``, ``p90_ms``, ``min_ms`` and ``repeats`` of timings given in seconds."""
    ms = np.asarray(list(seconds)) * 1e3
    return {"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
            "min_ms": float(np.min(ms)), "repeats": int(ms.size)}


def plan_latencies(configs: dict[str, mppi.MPPIConfig], guard, task, x0, repeats: int,
                   progress: bool = False, sample_devices=None, burst: int = BURST) -> dict[str, dict]:
    """:func:`summarize_ms` per named planner of one call for one car at ``x0 (nx,)`` as a
    car's controller makes it: ``u = Controller(...)(x0)`` (:class:`dualguard.controller.Controller`:
    each call from the state the last one returned, until ``u`` is read on the host), its
    samples split over ``sample_devices`` when given. Each is compiled first, then all are
    timed in turn, ``burst`` calls in a row (:func:`time_interleaved`), so their ratios
    hold on a drifting machine."""
    from tqdm.auto import tqdm

    x0 = placement.replicate(jnp.asarray(x0), sample_devices)
    calls = {}
    for name, config in tqdm(configs.items(), desc="compiling the timed planners", disable=not progress,
                             leave=False):
        calls[name] = functools.partial(Controller(config, guard, task, jax.random.PRNGKey(0), sample_devices), x0)
        calls[name]()
    return {name: summarize_ms(seconds) for name, seconds in time_interleaved(calls, repeats, burst=burst).items()}


def read_control(out) -> np.ndarray:
    """Waits for a plan's ``(state, u, info)`` as a car's controller does: ``u`` read by NumPy."""
    return np.asarray(out[1])


class ChainedPlan:
    """One per-call plan as a controller calls it, each call from the planner state the
    previous call returned (so buffers change from call to call, as they do in a car;
    a CUDA graph, for one, pays for that), waiting with ``wait((state, u, info))``."""

    def __init__(self, step: Callable, state: mppi.PlannerState, args: tuple, wait: Callable):
        self.step, self.state, self.args, self.wait = step, state, args, wait

    def __call__(self):
        out = self.step(self.state, *self.args)
        self.state = out[0]
        return self.wait(out)
