"""``dualguard bench``: benchmarks that print JSON, variants side by side in one run."""

from __future__ import annotations

import dataclasses
import functools
import sys
from typing import Annotated, Literal, Union

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from dualguard import controllers, mppi, placement
from dualguard.track import load_track
from sim.timing import ChainedPlan, read_control, summarize_ms, time_interleaved
from tools.common import CommandError, check_brt_grid, device_description, dumps, print_table, refuse_options
from tools.devices import ask_sample_devices, check_sample_devices, pin_cores, sample_devices_for, size_xla_cpu_pool


@dataclasses.dataclass(frozen=True)
class PlannerBench:
    """Planner latency per control step, measured after compilation, for every controller,
    K, H, backend and block. The controllers (and blocks) of one K, H and backend are timed
    in turn, call by call, so their ratios hold on a machine whose speed drifts. Prints one
    JSON object per line with --json."""

    json: bool = False
    """Print one JSON object per line (else a table)."""
    task: Literal["race", "nav"] = "race"
    """Cost and value grid: 'race' (the rc_lab track and its BRT) or 'nav' (Dubins among discs)."""
    track: str = "rc_lab"
    """Track for --task race (--task nav refuses it)."""
    controllers: str = "all"
    """'all' or a comma-separated list."""
    samples: tuple[int, ...] = (250, 1000, 4000)
    """K values."""
    horizons: tuple[int, ...] = (50, 100)
    """H values."""
    backends: Annotated[tuple[str, ...], tyro.conf.arg(help_behavior_hint="(default: scan, plus pallas on a GPU)")] = ()
    """Rollout backends to compare."""
    blocks: Annotated[tuple[int, ...], tyro.conf.arg(help_behavior_hint="(default: the planner's own)")] = ()
    """Samples per Pallas program to compare on the pallas backends (the planner's own is 16 for DualGuard, whose sample filter reads the value grid every step, 32 for the others); the scan backend has no programs (its rows say block null)."""
    repeats: int = 50
    """Timed calls per configuration (after two warm-up calls), interleaved across controllers, each from the planner state the previous call returned, as a controller calls it."""
    compare_graphs: bool = False
    """Also time each per-call plan compiled with XLA's default options, which on a GPU run the whole plan as one CUDA graph, beside `dualguard.placement.jit_plan`'s (no graphs); rows say which in `cuda_graphs`."""
    waits: tuple[Literal["outputs", "u", "host", "pinned"], ...] = ("outputs",)
    """How each timed call waits: 'outputs' (until every output of the plan is ready), 'u' (until the control is), 'host' (until the control is copied to host memory, as a controller that sends it to a car must), 'pinned' (the plan returns the control in pinned host memory, `dualguard.placement.jit_plan(config, control_to_host=True)`, and NumPy reads it). Several give one row each (`wait`)."""
    filter_kernels: tuple[Literal["auto", "xla", "native"], ...] = ("auto",)
    """How the scan rollout's sample filter reads the value grid on a CPU (`MPPIConfig.filter_kernel`): 'auto' (the compiled kernel of `dualguard.native` where it can be built), 'xla' (XLA's gather), 'native'. Several are timed in turn; rows say the one that ran in `filter_kernel` ('native' or 'xla'; null for a controller without the sample filter or on a Pallas backend)."""
    record: bool = False
    """Keep every sample's trajectory in the plan info (a viewer needs it, a controller not)."""
    inner_steps: int = 20
    """Also time this many planner steps chained inside one jitted loop, as in the closed loop (no host dispatch per step); reported per step as device_ms, timed chain_repeats times (a tenth of --repeats, at least 3); rows say the chain's length in inner_steps (0: skip this)."""
    resolution: float = 0.05
    """BRT grid spacing for --task race (metres; --task nav refuses it)."""
    headings: int = 64
    """BRT headings for --task race (--task nav refuses it)."""
    cpu_cores: int = 0
    """Pin the process to this many CPU cores (0: all). XLA sizes its CPU thread pool from the cores it may use; at K = 1000 one thread beats two on a 2-core machine, as a planner pinned to a core of a robot's computer would run."""
    xla_cpu_threads: int = 0
    """Run XLA's CPU work on this many threads (0: one per allowed core, XLA's default) without pinning the process: on the 2-core CPU one thread plans as fast or faster up to K = 1000, two at K = 4000 (docs/benchmarks.md). Rows say the pool's size in `xla_cpu_threads`."""
    sample_devices: int = 0
    """Split each plan's K samples over this many devices (`dualguard.placement.jit_plan(..., sample_devices=...)`; scan backend only). On a CPU, JAX is started with this many CPU devices, one per core, and each rolls out its share on its own core. 0 (auto): on a CPU, one device per usable core while each keeps at least 25,000 sample steps (K x H / devices; on the 2-core CPU two from K = 1000 at H = 50 or K = 500 at H = 100); one device elsewhere. Rows say `sample_devices`."""

    def run(self) -> int:
        _at_least("--samples", self.samples)
        _at_least("--horizons", self.horizons)
        _at_least("--repeats", (self.repeats,))
        _at_least("--inner-steps", (self.inner_steps,), 0)
        _some("--waits", self.waits)
        if self.task == "nav":
            refuse_options(self, _RACE_ONLY, "--task nav", "racing options; nav uses the `dualguard nav` world and its BRT")
        else:
            check_brt_grid(self.resolution, self.headings)
        _check_blocks(self.blocks)
        if self.cpu_cores and self.xla_cpu_threads:
            raise CommandError("give --cpu-cores or --xla-cpu-threads, not both")
        if self.cpu_cores:
            pin_cores(self.cpu_cores)
        check_sample_devices(self.sample_devices, self.samples, self.backends, "--backends")
        ask_sample_devices(self.sample_devices, [(k, h) for k in self.samples for h in self.horizons],
                           may_split=not self.backends or "scan" in self.backends)
        if self.xla_cpu_threads:
            size_xla_cpu_pool(self.xla_cpu_threads)
        names = controllers.parse_controllers(self.controllers)
        one_device = self.sample_devices <= 1
        backends = self.backends or (("scan", "pallas") if jax.default_backend() == "gpu" and one_device else ("scan",))
        for b in backends:
            if b not in mppi.BACKENDS or b == "auto":
                raise CommandError(f"unknown backend {b!r}; valid: scan, pallas, pallas_interpret")
            _check_backend("--backends", b)
        base, guard, task, x0 = _planner_setup(self.task, self.track, self.resolution, self.headings)
        placed_args = {}  # the (x0, guard, task) of each split, placed once
        dev = device_description()
        rows = []
        from tqdm.auto import tqdm

        combos = [(b, h, k) for b in backends for h in self.horizons for k in self.samples]
        for backend, h, k in tqdm(combos, desc="planner bench", file=sys.stderr, leave=False):
            kernel = backend.startswith("pallas")
            split = None if kernel else sample_devices_for(self.sample_devices, k, h)
            if split not in placed_args:
                placed_args[split] = placement.replicate((x0, guard, task), split)
            blocks = (self.blocks or (None,)) if kernel else (None,)
            graph_modes = (False, True) if self.compare_graphs else (False,)
            kinds = self.filter_kernels if not kernel else ("auto",)
            variants = [(name, block, graphs, wait, kind) for block in blocks for graphs in graph_modes
                        for wait in self.waits for kind in kinds for name in names]
            steps, calls, chains, resolved, filter_kernel = {}, {}, {}, {}, {}
            for name, block, graphs, wait, kind in variants:
                cfg = controllers.controller_config(name, base.with_(samples=k, horizon=h, backend=backend,
                                                                     block=block, record=self.record,
                                                                     filter_kernel=kind))
                state = mppi.init(cfg, jax.random.PRNGKey(0))
                resolved[name, block] = cfg.program_samples
                filter_kernel[name, kind] = _filter_kernel_of(cfg, guard)
                executable = (name, block, graphs, wait == "pinned", kind)
                if executable not in steps:
                    steps[executable] = _per_call_step(cfg, graphs, control_to_host=wait == "pinned",
                                                       sample_devices=split)
                calls[name, block, graphs, wait, kind] = ChainedPlan(
                    steps[executable], placement.replicate(state, split), placed_args[split], _WAITS[wait])
                if self.inner_steps and (name, block, kind) not in chains:
                    chained = _chained_plans(cfg, guard, task, x0, self.inner_steps, split)
                    chains[name, block, kind] = (lambda chained=chained, state=placement.replicate(state, split):
                                                 jax.block_until_ready(chained(state)))
            chain_repeats = max(3, self.repeats // 10)
            per_call = time_interleaved(calls, self.repeats)
            per_chain = time_interleaved(chains, chain_repeats)
            for name, block, graphs, wait, kind in variants:
                row = {"controller": name, "samples": k, "horizon": h, "backend": backend,
                       "block": resolved[name, block] if kernel else None,
                       "filter_kernel": filter_kernel[name, kind], "cuda_graphs": graphs, "wait": wait,
                       "record": self.record, "cpu_cores": dev["cpu_count"],
                       "xla_cpu_threads": self.xla_cpu_threads or dev["cpu_count"],
                       "sample_devices": len(split) if split else 1, "platform": dev["backend"],
                       "device": dev["device"], "task": self.task, "filter_threshold": base.filter_threshold,
                       **summarize_ms(per_call[name, block, graphs, wait, kind]), "inner_steps": self.inner_steps}
                if (name, block, kind) in per_chain:
                    row["device_ms"] = summarize_ms(per_chain[name, block, kind])["median_ms"] / self.inner_steps
                    row["chain_repeats"] = chain_repeats
                rows.append(row)
                if self.json:
                    print(dumps(row), flush=True)
        if not self.json:
            _print_planner(rows)
        return 0


def _filter_kernel_of(cfg, guard) -> str | None:
    """Which sample filter ``cfg``'s plan runs on this machine: 'native', 'xla', or None
    (no sample filter, or the Pallas kernel's own lookup)."""
    if not cfg.filter_samples or cfg.resolved_backend() != "scan":
        return None
    return "native" if mppi.uses_native_filter(cfg, guard) and jax.default_backend() == "cpu" else "xla"


# PlannerBench's racing-only options (field -> option), refused with --task nav.
_RACE_ONLY = {"track": "--track", "resolution": "--resolution", "headings": "--headings"}


def _at_least(option: str, values: tuple[int, ...], low: int = 1) -> None:
    """Refuses (one line naming ``option``) an empty ``values`` or a value below ``low``."""
    _some(option, values)
    for v in values:
        if v < low:
            raise CommandError(f"{option} must be at least {low}, got {v}")


def _check_blocks(blocks: tuple[int, ...]) -> None:
    """Refuses (one line) a ``--blocks`` value that is not a power of two."""
    for b in blocks:
        if b < 1 or b & (b - 1):
            raise CommandError(f"--blocks takes powers of two, got {b}")


def _check_backend(option: str, backend: str) -> None:
    """:func:`dualguard.mppi.check_backend` as one line naming ``option``."""
    try:
        mppi.check_backend(backend)
    except ValueError as err:
        raise CommandError(f"{option}: {err}") from None


def _some(option: str, values: tuple) -> None:
    """Refuses (one line naming ``option``) an empty ``values``."""
    if not values:
        raise CommandError(f"{option} needs at least one value")


def _per_call_step(cfg, cuda_graphs: bool, control_to_host: bool = False, sample_devices=None):
    """The plan called once per step: `dualguard.placement.jit_plan`, or jitted with XLA's default options
    (the whole plan as one CUDA graph on a GPU); the control in pinned host memory with
    ``control_to_host``; the samples split over ``sample_devices`` when given."""
    if not cuda_graphs:
        return placement.jit_plan(cfg, control_to_host, sample_devices)
    if sample_devices:
        split = placement.sample_split(sample_devices, cfg.samples)
        return jax.jit(functools.partial(mppi.plan, cfg, sample_sharding=split),
                       **placement.replicated_options(split.mesh, control_to_host))
    options = placement.control_to_host_options() if control_to_host else {}
    return jax.jit(functools.partial(mppi.plan, cfg), **options)


# How a timed plan call waits for its result ``(state, u, info)``.
_WAITS = {
    "outputs": jax.block_until_ready,
    "u": lambda out: out[1].block_until_ready(),
    "host": read_control,
    "pinned": read_control,
}


def _chained_plans(cfg, guard, task, x0, steps: int, sample_devices=None):
    """``steps`` planner calls in one jitted scan (the state carried), as in a closed loop;
    the samples split over ``sample_devices`` when given.

    Each step keeps what :func:`sim.closed_loop.control_step` records of the plan (the
    control, the output-filter flag and the fraction of filtered sample steps), so XLA
    cannot drop work the closed loop pays for.
    """
    split = placement.sample_split(sample_devices, cfg.samples) if sample_devices else None

    def chain(state, x0, guard, task):
        def body(st, _):
            st, u, info = mppi.plan(cfg, st, x0, guard, task, sample_sharding=split)
            return st, (u, info.output_filtered, info.filter_fraction)

        return jax.lax.scan(body, state, None, length=steps)

    if split is None:
        return jax.jit(lambda state: chain(state, x0, guard, task))
    replicated = jax.sharding.NamedSharding(split.mesh, jax.sharding.PartitionSpec())
    jitted = jax.jit(chain, in_shardings=replicated, out_shardings=replicated)
    args = placement.replicate((x0, guard, task), sample_devices)
    return lambda state: jitted(state, *args)


def _planner_setup(task_name: str, track: str, resolution: float = 0.05, headings: int = 64):
    """``(base config, guard, task, x0)`` for the benchmark task: for 'nav' the world, BRT,
    planner settings and auto filter threshold of `dualguard nav` with its defaults."""
    if task_name == "nav":
        from dualguard import filters, nav

        from tools.nav_tool import NavCommand

        command = NavCommand()
        world = nav.NavWorld.random(command.seed, command.num_obstacles)
        model = nav.default_model()
        guard, _ = command._guard(world, model, lambda m: print(m, file=sys.stderr))
        starts, goals = nav.sample_episodes(world, guard, 1, command.seed)
        base = command.planner_config(round(filters.recommended_threshold(guard, model, 0.02), 4))
        return base, guard, world.task(goals[0]), jnp.asarray(starts[0])
    from dualguard import racing

    setup = racing.load_setup(track, racing.BrtSettings(resolution=resolution, headings=headings),
                              log=lambda m: print(m, file=sys.stderr))
    return setup.base_config, setup.guard, setup.task, jnp.asarray(setup.track.start_pose, jnp.float32)


def _print_planner(rows):
    print_table(["controller", "K", "H", "backend", "block", "filter", "CUDA graphs", "wait", "median ms", "p90 ms",
                 "in-loop ms"],
                [[r["controller"], str(r["samples"]), str(r["horizon"]), r["backend"], str(r["block"] or "-"),
                  r["filter_kernel"] or "-", "yes" if r["cuda_graphs"] else "no", r["wait"], f"{r['median_ms']:.3f}",
                  f"{r['p90_ms']:.3f}", f"{r.get('device_ms', float('nan')):.3f}"] for r in rows])


@dataclasses.dataclass(frozen=True)
class BrtBench:
    """Wall time of a track's BRT from scratch (failure set and the time-converged solve;
    no cache): seconds once compiled (the best of the repeats after the first), and
    cold_seconds for the first solve in the process (compilation included)."""

    json: bool = False
    """Print one JSON object per track (else a table)."""
    tracks: tuple[str, ...] = ("rc_lab",)
    """Tracks to solve."""
    resolution: float = 0.05
    """Grid spacing in x and y, metres."""
    headings: int = 64
    """Grid nodes in heading."""
    accuracy: Literal["low", "medium", "high", "very_high"] = "medium"
    """hj_reachability scheme."""
    repeats: int = 2
    """Solves per track, at least 2: the first is cold (includes compilation, reported as cold_seconds); seconds is the fastest of the others."""

    def run(self) -> int:
        import time

        _some("--tracks", self.tracks)
        _at_least("--repeats", (self.repeats,), 2)
        check_brt_grid(self.resolution, self.headings)

        from dualguard import racing
        from dualguard.reach import SolverConfig

        dev = device_description()
        settings = racing.BrtSettings(resolution=self.resolution, headings=self.headings,
                                      solver=SolverConfig(accuracy=self.accuracy))
        rows = []
        for name in self.tracks:
            track = load_track(name)
            times, info = [], None
            for _ in range(self.repeats):
                t0 = time.perf_counter()
                _, info = racing.solve_track_brt(track, settings, progress=not self.json)
                times.append(time.perf_counter() - t0)
            row = {"track": name, "cells": info["cells"], "grid_shape": info["grid_shape"],
                   "backend": dev["backend"], "device": dev["device"], "accuracy": self.accuracy,
                   "seconds": min(times[1:]), "cold_seconds": times[0],
                   "converged": info["converged"], "horizon": info["horizon"], "max_change": info["max_change"],
                   "safe_fraction": info["safe_fraction"]}
            rows.append(row)
            if self.json:
                print(dumps(row), flush=True)
        if not self.json:
            print_table(["track", "cells", "backend", "seconds", "cold s", "converged", "horizon"],
                        [[r["track"], str(r["cells"]), r["backend"], f"{r['seconds']:.2f}",
                          f"{r['cold_seconds']:.2f}", str(r["converged"]), f"{r['horizon']:.2f}"] for r in rows])
        return 0


@dataclasses.dataclass(frozen=True)
class SimBench:
    """Closed-loop throughput in simulated car-seconds per wall-second, with and without
    the planner, for several numbers of parallel cars (MJX physics at 4 ms, 5 substeps per
    control step at 50 Hz). Without the planner the cars get a constant command. Both
    kinds of run are timed alike: inputs placed on the devices once, before the clock,
    and each timed call runs the compiled loop and waits for all its outputs on the
    device (the planner's per-step records are not copied to the host). Only the control
    steps cars ran count: a car that ended (off the track, say) adds no car-seconds after
    it, and rows say how many ended before --steps in ended_cars. Both kinds of loop stop
    once every car has ended; rows say how many steps the loop ran in loop_steps."""

    json: bool = False
    """Print one JSON object per line (else a table)."""
    cars: Annotated[tuple[int, ...], tyro.conf.arg(help_behavior_hint="(default: 1 64 1024, plus 8192 on a GPU)")] = ()
    """Batch sizes."""
    planners: tuple[str, ...] = ("none", "dualguard")
    """'none' (physics only) and/or controller names."""
    planner_cars_max: Annotated[int, tyro.conf.arg(
        help_behavior_hint="(default: 64 on a CPU, no limit on a GPU; 0 means the same)")] = 0
    """Largest batch run with a planner."""
    samples: int = 1000
    """MPPI samples K."""
    horizon: int = 100
    """MPPI horizon H."""
    steps: int = 50
    """Control steps per timed run."""
    repeats: int = 2
    """Timed runs per configuration (after compiling, reported as compile_seconds, and one untimed warm-up run); the best is reported."""
    impls: tuple[str, ...] = ("jax",)
    """MJX implementations to compare (jax; warp is refused by the batched environment, see docs/benchmarks.md)."""
    devices: Annotated[tuple[int, ...], tyro.conf.arg(help_behavior_hint="(default: 1 2 4 8 up to the visible devices)")] = ()
    """Device counts to spread the batch over; each run shards the cars with a NamedSharding on the batch axis. A batch runs only on the counts that divide it (the command refuses when none does)."""
    track: str = "rc_lab"
    """Track."""
    resolution: float = 0.05
    """BRT grid spacing (metres)."""
    headings: int = 64
    """BRT headings."""
    backend: Literal["auto", "scan", "pallas", "pallas_interpret"] = "auto"
    """Rollout backend of the planner runs: 'auto' (the fused kernel on a GPU, the scan elsewhere), 'scan', 'pallas' or 'pallas_interpret' (the kernel on a CPU, slow: for checks). Rows say the one that ran in `rollout`."""
    blocks: Annotated[tuple[int, ...], tyro.conf.arg(
        help=f"Samples per Pallas program to compare in the planner runs (the planner's own is 32, and 16 for "
             f"DualGuard below {mppi.BATCH_CARS_FOR_WARPS} cars a device); one row each, saying it in `block`. "
             f"The scan backend has no programs and refuses it.",
        help_behavior_hint="(default: the planner's own)")] = ()

    def run(self) -> int:
        import time

        from dualguard import racing
        from sim import env as env_lib, plant as plant_lib

        gpu = jax.default_backend() == "gpu"
        cars = self.cars or ((1, 64, 1024, 8192) if gpu else (1, 64, 1024))
        limit = self.planner_cars_max or (max(cars) if gpu else 64)
        visible = jax.devices()
        counts = self.devices or tuple(c for c in (1, 2, 4, 8) if c <= len(visible))
        runs = self._runs(cars, counts, limit, len(visible))
        track = load_track(self.track)
        setup = None  # physics alone needs no BRT
        if any(planner != "none" for planner, *_ in runs):
            setup = racing.load_setup(self.track, racing.BrtSettings(resolution=self.resolution,
                                                                     headings=self.headings),
                                      log=lambda m: print(m, file=sys.stderr))
        dev = device_description()
        rows = []
        from tqdm.auto import tqdm

        for impl in self.impls:
            env = env_lib.make_env(track, env_lib.EnvConfig(laps=100),
                                   plant_config=plant_lib.PlantConfig(impl=impl))
            plant = env.plant
            for planner, n, d, block in tqdm(runs, desc=f"sim bench ({impl})", file=sys.stderr, leave=False):
                keys = jax.random.split(jax.random.PRNGKey(0), n)
                cfg = None if planner == "none" else controllers.controller_config(
                    planner, setup.base_config.with_(samples=self.samples, horizon=self.horizon, record=False,
                                                     backend=self.backend, block=block))
                rollout = cfg and cfg.resolved_backend()
                lower, args = _sim_program(cfg, env, setup, keys, self.steps, visible[:d])
                t0 = time.perf_counter()
                compiled = lower(*args).compile()
                compile_s = time.perf_counter() - t0
                call = lambda: jax.block_until_ready(compiled(*args))
                t0 = time.perf_counter()
                ran, loop_steps = _steps_run(call())  # every run of the same cars and keys runs the same steps
                first_s = compile_s + time.perf_counter() - t0
                best = min(_timed(call) for _ in range(self.repeats))
                car_seconds = float(ran.sum()) * env.control_dt
                row = {"cars": n, "planner": planner, "impl": impl, "devices": d, "backend": dev["backend"],
                       "device": dev["device"], "samples": self.samples if planner != "none" else 0,
                       "horizon": self.horizon if planner != "none" else 0, "rollout": rollout,
                       "block": cfg.for_batch(n // d).program_samples if rollout and rollout != "scan" else None,
                       "steps": self.steps,
                       "ended_cars": int((ran < self.steps).sum()), "loop_steps": loop_steps,
                       "car_seconds": car_seconds,
                       "seconds": best, "car_seconds_per_second": car_seconds / best,
                       "physics_steps_per_second": float(ran.sum()) * plant.n_substeps / best,
                       "compile_seconds": compile_s, "first_call_seconds": first_s}
                rows.append(row)
                if self.json:
                    print(dumps(row), flush=True)
        if not self.json:
            print_table(["impl", "planner", "block", "cars", "devices", "car-s/s", "seconds", "steps", "ended",
                         "compile s"],
                        [[r["impl"], r["planner"], str(r["block"] or "-"), str(r["cars"]), str(r["devices"]),
                          f"{r['car_seconds_per_second']:.1f}", f"{r['seconds']:.3f}", str(r["steps"]),
                          str(r["ended_cars"]), f"{r['compile_seconds']:.1f}"] for r in rows])
        return 0

    def _runs(self, cars, counts, limit: int, visible: int) -> list[tuple[str, int, int, int | None]]:
        """The ``(planner, cars, devices, block)`` runs (block None: the planner's own,
        and for physics alone), the options checked first (one line each)."""
        for option, values in (("--cars", cars), ("--devices", counts), ("--steps", (self.steps,)),
                               ("--repeats", (self.repeats,)), ("--samples", (self.samples,)),
                               ("--horizon", (self.horizon,))):
            _at_least(option, values)
        _at_least("--planner-cars-max", (self.planner_cars_max,), 0)
        _some("--planners", self.planners)
        _some("--impls", self.impls)
        check_brt_grid(self.resolution, self.headings)
        for d in counts:
            if d > visible:
                raise CommandError(f"--devices {d} is more than the {visible} visible device(s)")
        for p in self.planners:
            if p != "none" and p not in controllers.CONTROLLERS:
                raise CommandError(f"--planners: unknown {p!r}; valid: none, {', '.join(controllers.CONTROLLER_NAMES)}")
        _check_blocks(self.blocks)
        _check_backend("--backend", self.backend)
        if self.blocks and mppi.resolve_backend(self.backend) == "scan":
            raise CommandError("--blocks needs the fused kernel (--backend pallas, or auto on a GPU); the scan "
                               "backend has no programs")
        if self.blocks and set(self.planners) == {"none"}:
            raise CommandError("--blocks needs a planner run (--planners has only 'none')")
        runs = [(p, n, d, b) for p in self.planners for n in cars for d in counts
                for b in ((None,) if p == "none" else self.blocks or (None,))
                if (p == "none" or n <= limit) and n % d == 0]
        if not runs:
            joined = lambda xs: " ".join(map(str, xs))  # noqa: E731
            if not any(n % d == 0 for n in cars for d in counts):
                raise CommandError(f"nothing to run: no --devices count ({joined(counts)}) divides a --cars "
                                   f"count ({joined(cars)}); give car counts that split evenly over the devices")
            raise CommandError(f"nothing to run: every --cars count ({joined(cars)}) is above the planners' "
                               f"limit of {limit} cars (--planner-cars-max), and --planners has no 'none'")
        return runs


def _timed(call) -> float:
    import time

    t0 = time.perf_counter()
    call()
    return time.perf_counter() - t0


def _sim_program(cfg, env, setup, keys, steps: int, devices):
    """``(lower, args)``: the timed loop of ``keys (N,)`` cars for ``steps`` control steps,
    the batch sharded over ``devices`` (``N`` a multiple of their count) and the rest
    replicated, as :func:`sim.closed_loop.run` lays them out; ``args`` are placed on the
    devices here, once, and ``lower(*args).compile()`` is the program to call with them.

    With a planner ``cfg`` it is the closed loop's own compiled loop
    (``sim.closed_loop.run_placed``, which ``closed_loop.run`` calls after placing its inputs and
    before copying every record to the host), returning ``(final states, records)``;
    with None, cars with a constant command, returning ``(loop steps, final states)``.
    Both loops stop once every car has ended.
    """
    from sim import closed_loop, env as env_lib

    if cfg is not None:
        batch, keys, (env, guard, task) = closed_loop.mesh_placement(devices, keys, (env, setup.guard, setup.task))
        return functools.partial(closed_loop.run_placed.lower, cfg, steps, batch), (env, guard, task, keys, None)
    batch, keys, env = closed_loop.mesh_placement(devices, keys, env)

    @jax.jit
    def run(env, keys):
        u = jnp.array([1.0, 0.05], jnp.float32)
        step = jax.vmap(lambda state: env_lib.step(env, state, u))
        states = jax.vmap(lambda key: env_lib.reset(env, key))(jax.lax.with_sharding_constraint(keys, batch))

        def cond(carry):
            t, states = carry
            return (t < steps) & ~jnp.all(states.done)

        return jax.lax.while_loop(cond, lambda carry: (carry[0] + 1, step(carry[1])), (jnp.int32(0), states))

    return run.lower, (env, keys)


def _steps_run(out) -> tuple[np.ndarray, int]:
    """``((N,) control steps each car ran, steps the loop ran)`` of a :func:`_sim_program`
    output: for the closed loop the steps its records say were active, for the physics
    loop the steps its final state counted before it ended (an ended car's state stops
    changing). Both loops stop once every car has ended, so the loop ran the most any car did."""
    from sim import closed_loop

    first, second = out
    if isinstance(second, closed_loop.StepRecord):
        ran = np.asarray(second.active).sum(axis=1)
        return ran, int(ran.max())
    return np.asarray(second.step), int(first)


@dataclasses.dataclass(frozen=True)
class BenchCommand:
    """Benchmarks, as a table or as JSON lines (--json): planner latency, BRT solve time, closed-loop throughput."""

    cmd: tyro.conf.OmitSubcommandPrefixes[Union[
        Annotated[PlannerBench, tyro.conf.subcommand("planner")],
        Annotated[BrtBench, tyro.conf.subcommand("brt")],
        Annotated[SimBench, tyro.conf.subcommand("sim")],
    ]]

    def run(self) -> int:
        return self.cmd.run()
