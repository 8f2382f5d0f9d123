"""``dualguard bench sim``: closed-loop throughput in simulated car-seconds per wall-second."""

from __future__ import annotations

import dataclasses
import functools
import sys
from typing import Annotated, Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from dualguard import controllers, mppi
from dualguard.track import load_track
from tools.common import (CommandError, check_at_least, check_backend_option, check_blocks, check_brt_grid, check_some,
                          device_description, dumps, print_table)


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
            check_at_least(option, values)
        check_at_least("--planner-cars-max", (self.planner_cars_max,), 0)
        check_some("--planners", self.planners)
        check_some("--impls", self.impls)
        check_brt_grid(self.resolution, self.headings)
        for d in counts:
            if d > visible:
                raise CommandError(f"--devices {d} is more than the {visible} visible device(s)")
        for p in self.planners:
            if p != "none" and p not in controllers.CONTROLLERS:
                raise CommandError(f"--planners: unknown {p!r}; valid: none, {', '.join(controllers.CONTROLLER_NAMES)}")
        check_blocks(self.blocks)
        check_backend_option("--backend", self.backend)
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
