"""Time-converged backward reachable tubes with hj_reachability.

Given a failure function ``l`` on a grid (``l <= 0`` is failure) and a vehicle model,
:func:`solve_brt` integrates the HJ variational inequality backwards in time (the
paper's Eqs. 4-8: control maximises, disturbance minimises, Hamiltonian clipped at 0
so the tube only grows) chunk by chunk, until the largest change of the value over
one chunk falls below a tolerance. The model object is the same one the planner rolls
out, so the HJ Hamiltonian and the safety filter's ``u*_safe`` cannot disagree.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.metadata
import math
import time
from typing import Literal

import hj_reachability as hj
import jax
import jax.numpy as jnp
import numpy as np

from dualguard.dynamics import coerce_number_fields
from dualguard.grid import GridSpec

ACCURACIES = ("low", "medium", "high", "very_high")

# The version of how a BRT is built from its recipe's settings: the failure function, the
# solve and its convergence rule. Every recipe carries it, so a change to that code that
# changes the values must bump it, and cached BRTs of the old code are rebuilt, not reused.
BRT_ALGORITHM = 1
# The HJ solver library that computes the values: every recipe carries its version too,
# so an upgrade (pyproject pins one) rebuilds cached BRTs instead of reusing the old ones.
SOLVER_LIBRARY = f"hj-reachability {importlib.metadata.version('hj-reachability')}"

# The solve keeps about ten float32 copies of the grid: 64 M nodes take some 2.5 GB.
# Callers that derive a grid from user settings check it against this first, so their
# error can name the setting (``racing.brt_grid``, ``nav.check_resolution``).
MAX_GRID_NODES = 64_000_000


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """HJ solve settings.

    Attributes:
        accuracy: hj_reachability scheme: low (1st order), medium (ENO2 + RK2), high, very_high.
        time_chunk: seconds of backward time between convergence checks.
        tolerance: converged once ``max |V(t - chunk) - V(t)| < tolerance`` (value units,
            metres) over the watched nodes (outside the failure set with ``|V| < band``)
            and no node changed sign over the chunk.
        band: value band around the zero level watched for convergence (metres; every node
            outside the failure set in a chunk where none lies in the band). Values
            further from the zero level keep creeping down after it settles; on rc_lab a
            band of 0.15 or 0.3 did not converge within 15 s, while V where the filter
            acts (up to 0.124) moved by at most 0.02 between the 2 s and the 15 s solve
            (docs/benchmarks.md, "BRT").
        max_horizon: give up (converged = False) after this many seconds, rounded up to
            whole chunks (a shorter last chunk would change less and look converged).
        cfl: CFL number of the explicit time integration.
    """

    accuracy: Literal["low", "medium", "high", "very_high"] = "medium"
    time_chunk: float = 0.25
    tolerance: float = 1e-3
    max_horizon: float = 15.0
    cfl: float = 0.75
    band: float = 0.1

    def __post_init__(self):
        if self.accuracy not in ACCURACIES:
            raise ValueError(f"unknown accuracy {self.accuracy!r}; valid: {', '.join(ACCURACIES)}")
        coerce_number_fields(self, ("time_chunk", "tolerance", "max_horizon", "cfl", "band"))
        for name in ("time_chunk", "tolerance", "max_horizon", "cfl", "band"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"SolverConfig.{name} must be positive, got {v!r}")


@dataclasses.dataclass(frozen=True)
class ReachReport:
    """What a solve reached."""

    grid_shape: tuple[int, ...]
    cells: int
    horizon: float
    converged: bool
    max_change: float
    sign_changes: int
    chunks: int
    wall_time: float

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def convergence_warning(info: dict, what: str) -> str | None:
    """The warning to print for a loaded BRT whose solve report ``info`` (a
    :meth:`ReachReport.to_dict`) says it did not converge, or None."""
    if info.get("converged") is not False:
        return None
    return (f"warning: {what} did not converge by its {info.get('horizon')} s horizon "
            f"(max change {info.get('max_change', float('nan')):.2g} near the zero level, "
            f"{info.get('sign_changes')} sign changes in the last chunk): its safe set may hold states "
            f"that are not safe")


class HJModel(hj.Dynamics):
    """Adapter exposing a :mod:`dualguard.dynamics` model to hj_reachability."""

    def __init__(self, model):
        lo, hi = model.control_bounds()
        dmax = np.asarray(model.disturbance_max, np.float32)
        super().__init__("max", "min", hj.sets.Box(jnp.asarray(lo), jnp.asarray(hi)),
                         hj.sets.Box(jnp.asarray(-dmax), jnp.asarray(dmax)))
        self.model = model

    def __call__(self, state, control, disturbance, time):
        return self.model.f(state, control, disturbance)

    def optimal_control_and_disturbance(self, state, time, grad_value):
        return (self.model.optimal_safe_control(state, grad_value),
                self.model.worst_disturbance(state, grad_value))

    def partial_max_magnitudes(self, state, time, value, grad_value_box):
        return self.model.max_partials(state)


def hj_grid(spec: GridSpec) -> hj.Grid:
    """The hj_reachability grid with exactly the nodes of ``spec``."""
    periodic = tuple(i for i, p in enumerate(spec.periodic) if p)
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(np.asarray(spec.lo, np.float32), np.asarray(spec.hi, np.float32)),
        spec.shape,
        periodic_dims=periodic if periodic else None,
    )
    for a in range(spec.ndim):
        if not np.allclose(np.asarray(grid.coordinate_vectors[a]), spec.coordinates(a), atol=1e-5):
            raise AssertionError(f"hj grid axis {a} disagrees with the GridSpec")
    return grid


def solve_brt(model, spec: GridSpec, failure: np.ndarray, config: SolverConfig = SolverConfig(),
              progress: bool = True, label: str = "BRT") -> tuple[np.ndarray, ReachReport]:
    """Solves for the time-converged BRT value function.

    Args:
        model: a :mod:`dualguard.dynamics` model (its ``f``, ``optimal_safe_control``,
            ``worst_disturbance`` and ``max_partials`` are used).
        spec: the grid, ``(nx, ny, ntheta)`` with theta periodic.
        failure: ``l`` at the nodes, shape ``spec.shape``; ``l <= 0`` is the failure set.
        config: solver settings.
        progress: show a progress bar over time chunks.

    Returns:
        ``values (*spec.shape)`` float32 (``V <= 0`` is the BRT) and a :class:`ReachReport`.
    """
    if spec.size > MAX_GRID_NODES:
        raise ValueError(f"{label}: a grid of {' x '.join(map(str, spec.shape))} = {spec.size:,} nodes is more "
                         f"than the solver's limit of {MAX_GRID_NODES:,}")
    failure = np.asarray(failure, np.float32)
    if failure.shape != spec.shape:
        raise ValueError(f"failure values have shape {failure.shape}, grid is {spec.shape}")
    if not np.all(np.isfinite(failure)):
        raise ValueError("failure values contain NaN/inf")
    grid = hj_grid(spec)
    max_chunks = int(math.ceil(config.max_horizon / config.time_chunk - 1e-9))

    # Convergence is judged where the filter looks: near the zero level (|V| < band) and
    # outside the failure set. Inside the failure set V <= l <= 0 is unsafe whatever its
    # value (and it keeps sliding towards the extrapolated grid edge); deep inside the
    # safe set the value keeps creeping for a long time (numerical viscosity, and on a
    # closed track the cap of its narrowest corner travelling round the lap) without
    # moving the zero level the filter uses.
    outside_failure = jnp.asarray(failure > 0)
    step = _ChunkStep(model, config.accuracy, config.cfl, config.time_chunk, config.band)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_chunks, desc=label, unit="chunk", leave=False)
    start = time.perf_counter()
    values = jnp.asarray(failure)
    t, change, converged, chunks, sign_changes = 0.0, float("inf"), False, 0, -1
    try:
        for chunks in range(1, max_chunks + 1):
            values, change_arr, flips_arr = _advance(step, grid, jnp.float32(t), values, outside_failure)
            change, sign_changes = float(change_arr), int(flips_arr)
            t -= config.time_chunk
            if bar is not None:
                bar.update(1)
                bar.set_postfix(horizon=f"{-t:.2f}s", change=f"{change:.2e}", flips=sign_changes)
            if not math.isfinite(change):
                raise FloatingPointError(f"HJ solve produced NaN/inf at horizon {-t:.2f} s")
            if change < config.tolerance and sign_changes == 0:
                converged = True
                break
    finally:
        if bar is not None:
            bar.close()
    out = np.asarray(values, np.float32)
    report = ReachReport(spec.shape, spec.size, round(-t, 6), converged, change, sign_changes, chunks,
                         time.perf_counter() - start)
    return out, report


@dataclasses.dataclass(frozen=True)
class _ChunkStep:
    """The static settings of one chunk of the solve (hashable: the key of its compiled
    :func:`_advance`, so every solve of one model, scheme and chunk on a grid of one shape
    reuses one executable; the tolerance and horizon only steer the host loop)."""

    model: object
    accuracy: str
    cfl: float
    time_chunk: float
    band: float


@functools.partial(jax.jit, static_argnums=0)
def _advance(step: _ChunkStep, grid: hj.Grid, t, values, outside_failure):
    """One chunk of backward time from ``t`` (float32 scalar) for ``values (*grid.shape)``.

    Args:
        outside_failure: ``(*grid.shape)`` bool, the nodes outside the failure set.

    Returns:
        ``(new values (*grid.shape), max change over the watched nodes (), sign flips ())``.
    """
    settings = hj.SolverSettings.with_accuracy(
        step.accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube, CFL_number=step.cfl)
    new = hj.step(settings, HJModel(step.model), grid, t, values, t - step.time_chunk, progress_bar=False)
    watched = outside_failure & (jnp.maximum(jnp.abs(new), jnp.abs(values)) < step.band)
    # With no node in the band (a grid coarser than the band, or a first short chunk),
    # the change is judged over every node outside the failure set: a max over no node
    # would read 0 and stop the solve before it started.
    watched = jnp.where(jnp.any(watched), watched, outside_failure)
    flips = jnp.sum(outside_failure & ((new > 0) != (values > 0)))
    return new, jnp.max(jnp.where(watched, jnp.abs(new - values), 0.0)), flips
