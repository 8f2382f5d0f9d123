"""``dualguard bench planner``: per-call and in-loop planner latency, variants side by side in one run."""

from __future__ import annotations

import dataclasses
import functools
import sys
from typing import Annotated, Literal

import jax
import jax.numpy as jnp
import tyro

from dualguard import controllers, mppi, placement
from dualguard.controller import Controller
from sim.timing import BURST, ChainedPlan, read_control, summarize_ms, time_interleaved
from tools.common import (CommandError, check_at_least, check_backend_option, check_blocks, check_brt_grid, check_some,
                          device_description, dumps, print_table, refuse_options)
from tools.devices import ask_sample_devices, check_sample_devices, pin_cores, sample_devices_for, size_xla_cpu_pool


@dataclasses.dataclass(frozen=True)
class PlannerBench:
    """Planner latency per control step, measured after compilation, for every controller,
    K, H, backend and block. The controllers (and blocks) of one K, H and backend are timed
    in turn, a burst of calls at a time (--burst), so their ratios hold on a machine whose
    speed drifts. Prints one JSON object per line with --json."""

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
    """Timed calls per configuration (after two warm-up calls), interleaved across controllers (see --burst), each from the planner state the previous call returned, as a controller calls it."""
    burst: int = BURST
    """Timed calls of one variant in a row, after one untimed call that follows the variant before (the turns go round the variants until each has --repeats): a car's controller calls one executable step after step, and a call right after another executable's cost 0.1-0.17 ms more on one H100 host, even a no-op's, 0.01-0.03 ms on another (docs/benchmarks.md). 1: every call follows another variant's. The chained loops are timed the same way; rows say `burst`."""
    compare_graphs: bool = False
    """Also time each per-call plan compiled with XLA's default options, which on a GPU run the whole plan as one CUDA graph, beside `dualguard.placement.jit_plan`'s (no graphs); rows say which in `cuda_graphs`."""
    waits: tuple[Literal["outputs", "u", "host", "pinned", "controller", "controller_blocking"], ...] = ("outputs",)
    """How each timed call waits: 'outputs' (until every output of the plan is ready), 'u' (until the control is), 'host' (until the control is copied to host memory, as a controller that sends it to a car must), 'pinned' (the plan returns the control in pinned host memory, `dualguard.placement.jit_plan(config, control_to_host=True)`, and NumPy reads it), 'controller' (`u = dualguard.controller.Controller(...)(x)`: as 'pinned', with the planner state and the plan info each packed into one buffer, and on a GPU polling for `u` rather than blocking on it; no CUDA-graph variant), 'controller_blocking' (the same Controller blocking on `u` on every device, `poll=False`). Several give one row each (`wait`)."""
    lookup_kernels: tuple[Literal["auto", "xla", "native"], ...] = ("auto",)
    """How the scan rollout reads the value grid on a CPU, in the sample filter and the BRT and Shield costs (`MPPIConfig.lookup_kernel`): 'auto' (the compiled kernels of `dualguard.native` where they can be built), 'xla' (XLA's gather), 'native'. Several are timed in turn; rows say the one that ran in `lookup_kernel` ('native' where a kernel read the grid, else 'xla'; null for a controller that reads no grid in its rollout, or on a Pallas backend)."""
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
    sample_devices: tuple[int, ...] = (0,)
    """Split each plan's K samples over this many devices (`dualguard.placement.jit_plan(..., sample_devices=...)`; scan backend only). On a CPU, JAX is started with this many CPU devices, one per core, and each rolls out its share on its own core. Several counts are timed in turn in this one process (JAX starts with the most that any of them needs; a smaller split takes the first devices), so their ratios hold on a machine whose speed drifts: processes of one count differed by up to 50 % on a 16-core host (docs/benchmarks.md). 0 (auto): on a CPU of two cores, one device per core while each keeps at least 25,000 sample steps (K x H / devices; two from K = 1000 at H = 50 or K = 500 at H = 100); on more cores, at most half of them, with at least 12,500 each; one device elsewhere. Rows say `sample_devices`."""

    def run(self) -> int:
        check_at_least("--samples", self.samples)
        check_at_least("--horizons", self.horizons)
        check_at_least("--repeats", (self.repeats,))
        check_at_least("--burst", (self.burst,))
        check_at_least("--inner-steps", (self.inner_steps,), 0)
        check_some("--waits", self.waits)
        if self.task == "nav":
            refuse_options(self, _RACE_ONLY, "--task nav", "racing options; nav uses the `dualguard nav` world and its BRT")
        else:
            check_brt_grid(self.resolution, self.headings)
        check_blocks(self.blocks)
        if self.cpu_cores and self.xla_cpu_threads:
            raise CommandError("give --cpu-cores or --xla-cpu-threads, not both")
        if self.cpu_cores:
            pin_cores(self.cpu_cores)
        check_some("--sample-devices", self.sample_devices)
        for n in self.sample_devices:
            check_sample_devices(n, self.samples, self.backends, "--backends")
        plans = [(k, h) for k in self.samples for h in self.horizons]
        for n in sorted(set(self.sample_devices)):  # each asks for at least its count: the most wins
            ask_sample_devices(n, plans, may_split=not self.backends or "scan" in self.backends)
        if self.xla_cpu_threads:
            size_xla_cpu_pool(self.xla_cpu_threads)
        names = controllers.parse_controllers(self.controllers)
        one_device = max(self.sample_devices) <= 1
        kernel_here = jax.default_backend() == "gpu" and one_device and mppi.pallas_triton_available()
        backends = self.backends or (("scan", "pallas") if kernel_here else ("scan",))
        for b in backends:
            if b not in mppi.BACKENDS or b == "auto":
                raise CommandError(f"unknown backend {b!r}; valid: scan, pallas, pallas_interpret")
            check_backend_option("--backends", b)
        base, guard, task, x0 = _planner_setup(self.task, self.track, self.resolution, self.headings)
        placed_args = {}  # the (x0, guard, task) of each split, placed once
        dev = device_description()
        rows = []
        from tqdm.auto import tqdm

        combos = [(b, h, k) for b in backends for h in self.horizons for k in self.samples]
        for backend, h, k in tqdm(combos, desc="planner bench", file=sys.stderr, leave=False):
            kernel = backend.startswith("pallas")
            splits = list(dict.fromkeys((None,) if kernel else
                                        (sample_devices_for(n, k, h) for n in self.sample_devices)))
            for split in splits:
                if split not in placed_args:
                    placed_args[split] = placement.replicate((x0, guard, task), split)
            blocks = (self.blocks or (None,)) if kernel else (None,)
            graph_modes = (False, True) if self.compare_graphs else (False,)
            kinds = self.lookup_kernels if not kernel else ("auto",)
            variants = [(name, block, graphs, wait, kind, split) for split in splits for block in blocks
                        for graphs in graph_modes for wait in self.waits for kind in kinds for name in names
                        if not (graphs and wait.startswith("controller"))]
            steps, calls, chains, resolved, lookup_kernel = {}, {}, {}, {}, {}
            for variant in variants:
                name, block, graphs, wait, kind, split = variant
                cfg = controllers.controller_config(name, base.with_(samples=k, horizon=h, backend=backend,
                                                                     block=block, record=self.record,
                                                                     lookup_kernel=kind))
                state = mppi.init(cfg, jax.random.PRNGKey(0))
                resolved[name, block] = cfg.program_samples
                lookup_kernel[name, kind] = _lookup_kernel_of(cfg, guard)
                if wait.startswith("controller"):
                    car = Controller(cfg, guard, task, jax.random.PRNGKey(0), split,
                                     poll=False if wait == "controller_blocking" else None)
                    calls[variant] = functools.partial(car, placed_args[split][0])
                else:
                    executable = (name, block, graphs, wait == "pinned", kind, split)
                    if executable not in steps:
                        steps[executable] = _per_call_step(cfg, graphs, control_to_host=wait == "pinned",
                                                           sample_devices=split)
                    calls[variant] = ChainedPlan(
                        steps[executable], placement.replicate(state, split), placed_args[split], _WAITS[wait])
                if self.inner_steps and (name, block, kind, split) not in chains:
                    chained = _chained_plans(cfg, guard, task, x0, self.inner_steps, split)
                    chains[name, block, kind, split] = (
                        lambda chained=chained, state=placement.replicate(state, split):
                        jax.block_until_ready(chained(state)))
            chain_repeats = max(3, self.repeats // 10)
            per_call = time_interleaved(calls, self.repeats, burst=self.burst)
            per_chain = time_interleaved(chains, chain_repeats, burst=self.burst)
            for variant in variants:
                name, block, graphs, wait, kind, split = variant
                row = {"controller": name, "samples": k, "horizon": h, "backend": backend,
                       "block": resolved[name, block] if kernel else None,
                       "lookup_kernel": lookup_kernel[name, kind], "cuda_graphs": graphs, "wait": wait,
                       "burst": self.burst, "record": self.record, "cpu_cores": dev["cpu_count"],
                       "xla_cpu_threads": self.xla_cpu_threads or dev["cpu_count"],
                       "sample_devices": len(split) if split else 1, "platform": dev["backend"],
                       "device": dev["device"], "task": self.task, "filter_threshold": base.filter_threshold,
                       **summarize_ms(per_call[variant]), "inner_steps": self.inner_steps}
                if (name, block, kind, split) in per_chain:
                    row["device_ms"] = summarize_ms(per_chain[name, block, kind, split])["median_ms"] / self.inner_steps
                    row["chain_repeats"] = chain_repeats
                rows.append(row)
                if self.json:
                    print(dumps(row), flush=True)
        if not self.json:
            _print_planner(rows)
        return 0


def _lookup_kernel_of(cfg, guard) -> str | None:
    """What reads the value grid in ``cfg``'s rollouts on this machine: 'native' (a kernel
    of `dualguard.native`, for the sample filter or the cost), 'xla', or None (no read in
    the rollout, or the Pallas kernel's own lookup)."""
    if not (cfg.filter_samples or mppi.cost_reads_value(cfg)) or cfg.resolved_backend() != "scan":
        return None
    return "native" if any(mppi.native_lookups(cfg, guard)) and jax.default_backend() == "cpu" else "xla"


# PlannerBench's racing-only options (field -> option), refused with --task nav.
_RACE_ONLY = {"track": "--track", "resolution": "--resolution", "headings": "--headings"}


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
    print_table(["controller", "K", "H", "backend", "block", "lookup", "CUDA graphs", "wait", "median ms", "p90 ms",
                 "in-loop ms"],
                [[r["controller"], str(r["samples"]), str(r["horizon"]), r["backend"], str(r["block"] or "-"),
                  r["lookup_kernel"] or "-", "yes" if r["cuda_graphs"] else "no", r["wait"], f"{r['median_ms']:.3f}",
                  f"{r['p90_ms']:.3f}", f"{r.get('device_ms', float('nan')):.3f}"] for r in rows])
