"""``dualguard nav``: the paper's planar-navigation example, all six controllers."""

from __future__ import annotations

import dataclasses
import math
import pathlib
import sys

import jax
import numpy as np

from dualguard import controllers, filters, mppi, nav
from dualguard.cache import cached_value_file
from dualguard.grid import ValueGrid
from dualguard.reach import SolverConfig, convergence_warning, solve_brt
from dualguard.files import atomic_write_bytes
from dualguard.value_file import load_external_grid_with_digest
from sim.randomize import check_seed
from sim.timing import plan_latencies
from tools.common import (CommandError, check_new_file, device_description, dumps, given_options, mean_se,
                          parse_threshold, print_table, versions)
from tools.devices import ask_sample_devices, check_sample_devices, refuse_kernel_split, sample_devices_for


@dataclasses.dataclass(frozen=True)
class NavCommand:
    """Planar navigation (paper Sec. IV): a Dubins car reaches random goals among circular
    obstacles; every controller runs the same seeded episodes. Prints crash %, goal-reached %,
    relative cost (to DualGuard, over the episodes both it and DualGuard finished) and planner time."""

    episodes: int = 10
    """Number of seeded episodes (random start and goal)."""
    samples: int = 250
    """MPPI samples K."""
    horizon: int = 50
    """MPPI horizon H (steps of 0.02 s)."""
    seed: int = 0
    """Seed for the obstacle field, the episodes and the planner noise."""
    controllers: str = "all"
    """'all' or a comma-separated list of obs_penalty, brt_penalty, obs_penalty_lrf, brt_penalty_lrf, shield_mppi, dualguard."""
    steps: int = 1000
    """Time limit per episode, in control steps (50 Hz)."""
    obstacles: pathlib.Path | None = None
    """JSON obstacle list ({"x": [...], "y": [...], "r": [...]} or {"obstacles": [[x, y, r], ...]}); default: a random field from --seed."""
    num_obstacles: int = 25
    """Obstacles in the random field."""
    value_file: pathlib.Path | None = None
    """Externally computed value grid (.npz with values, x, y, theta) to use instead of the HJ solve; needs the --obstacles it was computed for."""
    resolution: tuple[int, int, int] = (101, 101, 64)
    """BRT grid nodes (counts, not metres as elsewhere) in x, y, theta."""
    pad: float = 0.05
    """Failure-set padding for the BRT (metres), absorbing its numerical error."""
    threshold: str = "auto"
    """Filter threshold on V, or 'auto' (one step's worst fall of V plus the grid's error, from the BRT)."""
    temperature: float = 5.0
    """MPPI temperature lambda."""
    noise_std: float = 4.0
    """Std of the turn-rate perturbations (rad/s)."""
    json: bool = False
    """Print one JSON object instead of the table."""
    out: pathlib.Path | None = None
    """Also write the JSON result to this file (an existing one is refused unless --force)."""
    force: bool = False
    """Replace an existing --out file."""
    sample_devices: int = 0
    """Time each planner (comp. ms) with its K samples split over this many devices (`dualguard.placement.jit_plan(..., sample_devices=...)`; the scan rollout, so a CPU). On a CPU, JAX is started with this many CPU devices, one per core. 0 (auto): on a CPU of two cores, one device per core while each keeps at least 25,000 sample steps (K x H / devices; the default K = 250, H = 50 stays on one); on more cores, at most half of them, with at least 12,500 each; one device elsewhere. The episodes run on one device either way, so the other columns do not change."""

    def validate(self) -> None:
        """Checks the numeric options (before anything is loaded or solved)."""
        if self.episodes < 1 or self.samples < 1 or self.horizon < 1 or self.steps < 1:
            raise CommandError("--episodes, --samples, --horizon and --steps must be positive")
        if self.num_obstacles < 1:
            raise CommandError(f"--num-obstacles must be >= 1, got {self.num_obstacles}")
        if not (math.isfinite(self.pad) and self.pad >= 0):
            raise CommandError(f"--pad must be a finite number >= 0, got {self.pad}")
        nav.check_resolution(self.resolution, "--resolution")
        check_seed(self.seed, "--seed")
        if self.value_file is not None and self.obstacles is None:
            raise CommandError(f"{self.value_file}: --value-file needs the --obstacles it was computed for "
                               f"(without --obstacles the arena is a random field from --seed)")
        for option in given_options(self, {name: f"--{name.replace('_', '-')}" for name in sorted(self._unused())}):
            used = "--obstacles" if option == "--num-obstacles" else "--value-file"
            raise CommandError(f"{option} is not used with {used}; leave it out")
        self.planner_config(0.0)  # --temperature and --noise-std, before the BRT solve

    def _unused(self) -> set[str]:
        """The options that others leave unused: resolution and pad with --value-file,
        num_obstacles with --obstacles."""
        return ({"resolution", "pad"} if self.value_file is not None else set()) | (
            {"num_obstacles"} if self.obstacles is not None else set())

    def planner_config(self, threshold: float) -> mppi.MPPIConfig:
        """The settings every controller is built from."""
        return mppi.MPPIConfig(model=nav.default_model(), samples=self.samples, horizon=self.horizon, dt=0.02,
                               temperature=self.temperature, noise_std=(self.noise_std,),
                               filter_threshold=threshold)

    def run(self) -> int:
        check_sample_devices(self.sample_devices, (self.samples,))
        ask_sample_devices(self.sample_devices, [(self.samples, self.horizon)])
        self.validate()
        names = controllers.parse_controllers(self.controllers)
        threshold = parse_threshold(self.threshold)
        log = (lambda m: print(m, file=sys.stderr)) if self.json else print
        world = nav.NavWorld.from_file(self.obstacles) if self.obstacles else nav.NavWorld.random(
            self.seed, self.num_obstacles)
        if self.out is not None:
            check_new_file(self.out, self.force)
        model = nav.default_model()
        guard, brt_info = self._guard(world, model, log)
        if threshold is None:
            threshold = round(filters.recommended_threshold(guard, model, 0.02), 4)
        starts, goals = nav.sample_episodes(world, guard, self.episodes, self.seed)
        base = self.planner_config(threshold)
        split = self._sample_devices(base)
        results = {}
        from tqdm.auto import tqdm

        for name in tqdm(names, desc="controllers", disable=self.json, leave=False):
            cfg = controllers.controller_config(name, base)
            r = nav.run_episodes(cfg, guard, world, starts, goals, self.steps, seed=self.seed)
            results[name] = jax.tree_util.tree_map(np.asarray, r)
        timing = plan_latencies({name: controllers.controller_config(name, base) for name in names}, guard,
                                world.task(goals[0]), starts[0], repeats=30, progress=not self.json,
                                sample_devices=split)
        config = dict(self._config(world, threshold, brt_info), comp_time_devices=len(split) if split else 1)
        report = _report(names, results, timing, config)
        text = dumps(report, indent=None)
        if self.out:
            atomic_write_bytes(self.out, (dumps(report, indent=2) + "\n").encode(), parents=True)
        if self.json:
            print(text)
        else:
            _print(report)
        return 0

    def _sample_devices(self, base: mppi.MPPIConfig) -> tuple | None:
        """The devices the timed planners split their samples over (``None``: one)."""
        split = sample_devices_for(self.sample_devices, self.samples, self.horizon)
        refuse_kernel_split(split, "nav's planner", base.resolved_backend(), "leave --sample-devices at 0 or 1 here")
        return split

    def _guard(self, world, model, log):
        if self.value_file is not None:
            guard, digest = load_external_grid_with_digest(self.value_file)
            nav.check_grid_covers(world, guard.spec, self.value_file)
            return guard, {"source": str(self.value_file), "sha256": digest}
        spec = nav.grid_spec(world, self.resolution)
        solver = SolverConfig()
        recipe = dict(nav.brt_recipe(world, model, spec, solver), pad=self.pad)

        def build():
            log(f"solving the navigation BRT on {spec.shape} ({spec.size} cells)...")
            values, report = solve_brt(model, spec, nav.failure_values(world, spec) - self.pad, solver,
                                       progress=not self.json, label="nav BRT")
            return ValueGrid.from_values(spec, values), report.to_dict()

        vf = cached_value_file("nav", recipe, build, log=log)
        warning = convergence_warning(vf.info, "the navigation BRT")
        if warning:
            log(warning)
        return vf.grid, dict(vf.info, fingerprint=vf.fingerprint, source=str(vf.path))

    def _config(self, world, threshold, brt_info) -> dict:
        """The options that were used (none of :meth:`_unused`) and what the run was built from."""
        cfg = {k: (str(v) if isinstance(v, pathlib.Path) else v) for k, v in dataclasses.asdict(self).items()
               if k not in self._unused()}
        cfg.update(threshold_used=threshold, world=world.describe(), brt=brt_info,
                   versions=versions(), device=device_description())
        return cfg


def _report(names, results, timing, config) -> dict:
    """Per-controller rows; ``rel_cost`` of a controller is the mean (and standard error)
    of its cost over the reference's in the ``rel_cost_episodes`` episodes both finished."""
    ref = "dualguard" if "dualguard" in names else names[0]
    finished = {n: results[n].reached & ~results[n].crashed for n in names}
    out = {}
    for n in names:
        r = results[n]
        paired = finished[n] & finished[ref]
        ratios = r.cost[paired] / results[ref].cost[paired]
        rel, rel_se = mean_se(ratios)
        out[n] = {
            "episodes": int(r.crashed.size),
            "crashes": int(r.crashed.sum()),
            "crash_rate": float(r.crashed.mean()),
            "goal_rate": float(r.reached.mean()),
            "timeout_rate": float((~r.crashed & ~r.reached).mean()),
            "rel_cost": rel,
            "rel_cost_se": rel_se,
            "rel_cost_episodes": int(paired.sum()),
            "comp_time_ms": timing[n]["median_ms"],
            "comp_time_p90_ms": timing[n]["p90_ms"],
            "interventions": float(r.interventions.sum() / max(1, r.steps.sum())),
            "min_margin": float(r.min_margin.min()),
        }
    config = dict(config, rel_cost_reference=ref)
    return {"controllers": out, "config": config}


def _print(report: dict) -> None:
    rows = []
    for n, r in report["controllers"].items():
        rel = "n/a" if not np.isfinite(r["rel_cost"]) else (
            f"{r['rel_cost']:.3f}" + ("" if not np.isfinite(r["rel_cost_se"]) else f" ± {r['rel_cost_se']:.3f}"))
        rows.append([controllers.LABELS[n], f"{100 * r['crash_rate']:.0f}", f"{100 * r['goal_rate']:.0f}", rel,
                     str(r["rel_cost_episodes"]), f"{r['comp_time_ms']:.2f}", f"{r['min_margin']:.3f}"])
    cfg = report["config"]
    ref = cfg["rel_cost_reference"]
    print(f"planar navigation: {cfg['episodes']} episodes, K={cfg['samples']}, H={cfg['horizon']}, "
          f"threshold={cfg['threshold_used']}, rel. cost to {ref} over the episodes (rel. n) "
          f"that both the controller and {ref} finished")
    print_table(["controller", "crash %", "goal %", "rel. cost", "rel. n", "comp. ms", "min margin m"], rows)
    if cfg["comp_time_devices"] > 1:
        print(f"comp. ms: each planner's samples split over {cfg['comp_time_devices']} devices.")
