"""Headless, batched evaluation of the six controllers on a track with the MJX car.

Controllers run batched with the episodes in a compiled closed loop: they are traced
switches of one planner (:class:`dualguard.mppi.Switches`), one loop for those that
filter their samples and one for the rest, and episode ``i`` of every controller
shares the same random stream (start,
randomisation, observation noise, planner noise), so the comparison uses common random
numbers. Planner compute time is measured separately, per controller, with its static
configuration on one car, as a car's controller calls it: from the call until ``u`` is
read on the host (:func:`sim.timing.plan_latencies`, all controllers timed in turn).
In a multi-process job (``jax.distributed``) the episodes are sharded over every
process's devices and gathered on each; only process 0 times the planners and
summarises.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from dualguard import controllers, mppi, racing
from sim import closed_loop, env as env_lib, events, plant as plant_lib, randomize
from sim.timing import plan_latencies

TABLE_FIELDS = ("episodes", "failures", "failure_rate", "rel_cost", "rel_cost_se", "rel_cost_episodes",
                "comp_time_ms", "speed_mps", "lap_time_s", "laps", "interventions", "min_value", "max_mismatch_mps")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """What to evaluate.

    Attributes:
        track: registered track name or file.
        controllers: controller names.
        episodes: episodes per controller.
        laps: laps per episode.
        samples, horizon: MPPI ``K`` and ``H``.
        seed: seed of everything random.
        k_c: weight of the centre-line distance in the cost (13).
        threshold: filter threshold on V (None: one step's worst fall of V plus the grid's
            error, :func:`dualguard.filters.recommended_threshold`).
        obs_noise: std of the observation noise on (x, y, theta, v).
        randomization: domain-randomisation ranges.
        time_limit: seconds per episode (None: 30 s per lap).
        backend: rollout backend (auto: Pallas on a GPU).
        timing_repeats: planner calls timed per controller.
        brt: the BRT's grid and solver settings.
    """

    track: str = "rc_lab"
    controllers: tuple[str, ...] = controllers.CONTROLLER_NAMES
    episodes: int = 1
    laps: int = 3
    samples: int = 1000
    horizon: int = 100
    seed: int = 0
    k_c: float = 0.5
    threshold: float | None = None
    obs_noise: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    randomization: randomize.RandomizationConfig = randomize.RandomizationConfig()
    time_limit: float | None = None
    backend: str = "auto"
    timing_repeats: int = 50
    brt: racing.BrtSettings = racing.BrtSettings()

    def __post_init__(self):
        for name in self.controllers:
            if name not in controllers.CONTROLLERS:
                raise ValueError(f"unknown controller {name!r}; valid: {', '.join(controllers.CONTROLLER_NAMES)}")
        if not self.controllers:
            raise ValueError("no controller to evaluate")
        repeated = sorted({name for name in self.controllers if self.controllers.count(name) > 1})
        if repeated:
            raise ValueError(f"controller named twice: {', '.join(repeated)}")
        object.__setattr__(self, "seed", randomize.check_seed(self.seed))
        # Checks laps, time_limit and obs_noise before any BRT is loaded (evaluate's car runs
        # at the plant's default control period).
        env_lib.episode_steps(self.env_config(), plant_lib.PlantConfig().control_dt)
        for name in ("episodes", "laps", "samples", "horizon", "timing_repeats"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not (math.isfinite(self.k_c) and self.k_c >= 0):
            raise ValueError(f"k_c must be >= 0, got {self.k_c!r}")
        mppi.check_backend(self.backend)


    def env_config(self) -> env_lib.EnvConfig:
        """The episode settings of this evaluation."""
        return env_lib.EnvConfig(laps=self.laps, time_limit=self.time_limit, obs_noise=self.obs_noise,
                                 randomization=self.randomization)


@dataclasses.dataclass
class EvalResult:
    """Everything an evaluation produced (host arrays)."""

    config: EvalConfig
    summary: dict | None  # None on the processes other than 0 of a multi-process job
    details: dict
    setup: racing.RacingSetup
    planner: mppi.MPPIConfig  # the settings every controller was built from (threshold, K, H, backend)


def evaluate(cfg: EvalConfig, log: Callable[[str], None] = print, progress: bool = True, loop_devices=None,
             sample_devices=None) -> EvalResult:
    """Runs the evaluation; see the module docstring.

    Args:
        loop_devices: the devices the closed loop's batch is spread over (default: every
            visible device, :func:`sim.closed_loop.run`).
        sample_devices: the devices each timed planner splits its samples over
            (``dualguard.placement.jit_plan``'s ``sample_devices``; default: one).
    """
    setup = racing.load_setup(cfg.track, cfg.brt, log=log)
    setup = dataclasses.replace(setup, task=dataclasses.replace(setup.task, k_c=cfg.k_c))
    threshold = setup.base_config.filter_threshold if cfg.threshold is None else cfg.threshold
    base = setup.base_config.with_(samples=cfg.samples, horizon=cfg.horizon, filter_threshold=threshold,
                                   backend=cfg.backend, record=False)
    env = env_lib.make_env(setup.track, cfg.env_config())
    names = cfg.controllers
    n = cfg.episodes
    episode_keys = jax.random.split(jax.random.PRNGKey(cfg.seed), n)
    log(f"closed loop: {len(names)} controllers x {n} episodes, up to {env.max_steps} steps of "
        f"{env.control_dt:.2f} s (K={cfg.samples}, H={cfg.horizon}) on {jax.default_backend()}")
    runs = {}
    for group in _groups(names):
        # One compiled loop per group; the sample filter (the expensive part) is compiled
        # in only for the controllers that use it.
        capable = base.with_(filter_samples=controllers.CONTROLLERS[group[0]]["filter_samples"])
        switches = jax.tree_util.tree_map(
            lambda *xs: jnp.repeat(jnp.stack(xs), n, axis=0),
            *[mppi.Switches.of(controllers.controller_config(name, base)) for name in group])
        keys = jnp.tile(episode_keys, (len(group), 1))
        log(f"  compiling and running {', '.join(group)}...")
        out = closed_loop.run(capable, env, setup.guard, setup.task, keys, env.max_steps, switches, loop_devices)
        out = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(out))
        for i, name in enumerate(group):
            runs[name] = jax.tree_util.tree_map(lambda a: a[i * n:(i + 1) * n], out)
    final, records = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *[runs[name] for name in names])
    details = _details(names, n, final, records, env)
    if jax.process_index() != 0:  # process 0 of a multi-process job times and summarises
        return EvalResult(cfg, None, details, setup, base)
    log("  timing each planner for one car...")
    timing = plan_latencies({name: controllers.controller_config(name, base) for name in names}, setup.guard,
                            setup.task, jnp.asarray(setup.track.start_pose, jnp.float32), cfg.timing_repeats,
                            progress, sample_devices)
    summary = summarize(names, details, timing, setup.base_config.model.disturbance_max, env.control_dt)
    summary["comp_time_devices"] = len(sample_devices) if sample_devices else 1
    return EvalResult(cfg, summary, details, setup, base)


def _groups(names) -> list[tuple[str, ...]]:
    """Controllers grouped by whether they filter their samples (registry order kept)."""
    groups: dict[bool, list[str]] = {}
    for name in names:
        groups.setdefault(controllers.CONTROLLERS[name]["filter_samples"], []).append(name)
    return [tuple(g) for g in groups.values()]


def _details(names, n, final, records, env) -> dict:
    c = len(names)
    shape = lambda a: a.reshape((c, n) + a.shape[1:])
    return {
        "controllers": np.asarray(names),
        "states": shape(records.state), "controls": shape(records.control),
        "filtered": shape(records.filtered), "sample_filtered": shape(records.sample_filtered),
        "values": shape(records.value), "costs": shape(records.cost), "mismatch": shape(records.mismatch),
        "active": shape(records.active),
        "reason": shape(final.reason), "event_xy": shape(final.event_xy), "event_time": shape(final.event_time),
        "laps": shape(final.laps.laps), "lap_times": shape(final.laps.lap_times),
        "distance": shape(final.laps.distance), "clearance": shape(final.clearance),
        "start_pose": np.asarray(env.start_pose), "dt": np.float64(env.control_dt),
    }


def settled_steps(active: np.ndarray, reason: np.ndarray) -> np.ndarray:
    """``active (..., T)`` less the step on which an unstable episode diverged: the state
    that step arrived at (NaN or absurd) would turn the speed and mismatch statistics into
    NaN. The value, cost and filter flags of that step are of the state it left, and stay."""
    steps = active.shape[-1]
    last = steps - 1 - np.argmax(active[..., ::-1], axis=-1)
    diverged = (reason == events.UNSTABLE) & active.any(-1)
    return active & ~((np.arange(steps) == last[..., None]) & diverged[..., None])


def summarize(names, details, timing, disturbance_max, dt) -> dict:
    """Per-controller table (the paper's Table I columns plus diagnostics).

    ``rel_cost`` of a controller is the mean of its episode costs over the reference's
    (DualGuard when evaluated, else the first controller) in the episodes that both of
    them completed, ``rel_cost_episodes`` of them, with the standard error of that mean:
    one controller's failure leaves the others' comparisons as they were."""
    reason, active = details["reason"], details["active"]
    failed = np.isin(reason, events.FAILURES)
    completed = reason == events.LAPS_COMPLETED
    run_cost = np.sum(np.where(active, details["costs"], 0.0), axis=-1) * dt
    ref = names.index("dualguard") if "dualguard" in names else 0
    out = {}
    settled = settled_steps(active, reason)
    for i, name in enumerate(names):
        act, arrived = active[i], settled[i]
        paired = completed[i] & completed[ref]
        ratios = run_cost[i, paired] / run_cost[ref, paired]
        rel = float(np.mean(ratios)) if ratios.size else float("nan")
        rel_se = float(np.std(ratios, ddof=1) / math.sqrt(ratios.size)) if ratios.size > 1 else float("nan")
        lap_times = details["lap_times"][i]
        # No settled step (every episode diverged at once): nothing was measured, so NaN, not 0.
        mismatch = np.abs(details["mismatch"][i][arrived]) if arrived.any() else np.full((1, 3), np.nan)
        failures = [
            {"episode": int(e), "reason": events.REASONS[int(reason[i, e])], "time_s": float(details["event_time"][i, e]),
             "x": float(details["event_xy"][i, e, 0]), "y": float(details["event_xy"][i, e, 1])}
            for e in np.nonzero(failed[i])[0]]
        out[name] = {
            "episodes": int(reason.shape[1]),
            "failures": int(failed[i].sum()),
            "failure_rate": float(failed[i].mean()),
            "rel_cost": rel,
            "rel_cost_se": rel_se,
            "rel_cost_episodes": int(paired.sum()),
            "comp_time_ms": timing[name]["median_ms"],
            "comp_time_p90_ms": timing[name]["p90_ms"],
            "speed_mps": float(details["states"][i][..., 3][arrived].mean()) if arrived.any() else float("nan"),
            "lap_time_s": float(np.nanmean(lap_times)) if np.isfinite(lap_times).any() else float("nan"),
            "laps": float(details["laps"][i].mean()),
            "interventions": float(details["filtered"][i][act].mean()) if act.any() else 0.0,
            "sample_interventions": float(details["sample_filtered"][i][act].mean()) if act.any() else 0.0,
            "min_value": float(np.min(details["values"][i][act])) if act.any() else float("nan"),
            "max_mismatch_mps": float(mismatch[:, :2].max()),
            "p95_mismatch_mps": float(np.percentile(mismatch[:, :2].max(-1), 95)),
            "max_yaw_rate_mismatch": float(mismatch[:, 2].max()),
            "mismatch_exceeds_bound": (bool(np.any(mismatch[:, :2] > np.asarray(disturbance_max)))
                                       if arrived.any() else None),
            "min_clearance_m": float(details["clearance"][i].min()),
            "cost": float(run_cost[i].mean()),
            "outcomes": {r: int(np.sum(reason[i] == k)) for k, r in enumerate(events.REASONS) if np.any(reason[i] == k)},
            "failure_events": failures,
        }
    return {"controllers": out, "rel_cost_reference": names[ref],
            "disturbance_bound_mps": [float(b) for b in disturbance_max]}
