"""``dualguard eval``: every controller on a track with the MJX car; the paper's metrics."""

from __future__ import annotations

import dataclasses
import datetime
import pathlib
import sys
from typing import Annotated

import tyro

from dualguard import controllers, mppi, racing
from dualguard.track import track_names
from sim import evaluate, randomize, report
from tools.common import (CommandError, bicycle_with_disturbance, check_brt_grid, check_writable, device_description,
                          named, parse_threshold, refuse_options, versions)
from tools.devices import (ask_sample_devices, check_sample_devices, join_job, refuse_kernel_split, sample_devices_for,
                           size_xla_cpu_pool)

# Library field names as the settings' errors name them, and the options that set them.
OPTION_NAMES = {"episodes": "--episodes", "laps": "--laps", "samples": "--samples", "horizon": "--horizon",
                "seed": "--seed", "k_c": "--k-c", "time_limit": "--time-limit", "obs_noise": "--obs-noise",
                "friction_scale": "--friction", "mass_scale": "--mass", "gain_scale": "--gain", "lag_tau": "--lag"}

# The options that describe a multi-process job (--distributed).
JOB_OPTIONS = {"coordinator": "--coordinator", "num_processes": "--num-processes", "process_id": "--process-id"}


@dataclasses.dataclass(frozen=True)
class EvalCommand:
    """Run the controllers on a track with the MuJoCo MJX car (the planner rolls out the
    kinematic bicycle, so model mismatch is real and measured), headless and batched, and
    write summary.json/.csv, details.npz, trajectories.png and table.png. With no options:
    a short default on rc_lab (the BRT is built and cached if needed)."""

    track: str = "rc_lab"
    """Registered track name or a track file."""
    controllers: str = "all"
    """'all' or a comma-separated list of obs_penalty, brt_penalty, obs_penalty_lrf, brt_penalty_lrf, shield_mppi, dualguard."""
    episodes: int = 1
    """Episodes per controller (episode i of every controller shares its random stream)."""
    laps: int = 3
    """Laps per episode."""
    samples: int = 1000
    """MPPI samples K."""
    horizon: int = 100
    """MPPI horizon H (steps of 0.02 s)."""
    seed: int = 0
    """Seed of everything random."""
    out: pathlib.Path | None = None
    """Output directory (default results/eval-<track>-<seed>-<time>)."""
    k_c: float = 0.5
    """Weight of the distance from the centre line in the cost (13)."""
    threshold: str = "auto"
    """Filter threshold on V, or 'auto' (one step's worst fall of V plus the grid's error)."""
    obs_noise: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """Std of observation noise on x, y (m), theta (rad), v (m/s); the six planners read x, y and theta only (the kinematic model takes V as a control), so the v noise changes nothing for them."""
    friction: tuple[float, float] = (1.0, 1.0)
    """Domain randomisation: friction scale range."""
    mass: tuple[float, float] = (1.0, 1.0)
    """Domain randomisation: mass and inertia scale range."""
    gain: tuple[float, float] = (1.0, 1.0)
    """Domain randomisation: drive gain scale range."""
    lag: tuple[float, float] = (0.0, 0.0)
    """Domain randomisation: speed-command lag time constant range (s)."""
    time_limit: float | None = None
    """Seconds per episode (default 30 s per lap)."""
    backend: str = "auto"
    """Rollout backend: auto (Pallas on a GPU, scan on a CPU), scan, pallas (GPU only) or pallas_interpret (the Pallas kernel interpreted on any device; slow, for checks)."""
    resolution: float = 0.05
    """BRT grid spacing in x and y (metres)."""
    headings: int = 64
    """BRT grid nodes in heading."""
    disturbance: tuple[float, float] = (0.1, 0.1)
    """Bound on the disturbance velocities dx, dy (m/s) of the BRT and the planner's model (the summary says where the MJX car's measured mismatch exceeds it)."""
    distributed: bool = False
    """Join a multi-process JAX job first (jax.distributed.initialize; one process per host, or per GPU with $JAX_LOCAL_DEVICE_IDS naming its GPU), every process started with the same options: the episodes are then sharded over every process's devices, and only process 0 times the planners, writes the results and prints the table. --coordinator, --num-processes and --process-id describe the job; what they leave out comes from $JAX_COORDINATOR_ADDRESS or the scheduler (SLURM, Open MPI, Kubernetes, Cloud TPU). CPU processes exchange results over Gloo."""
    coordinator: Annotated[str | None, tyro.conf.arg(
        help_behavior_hint="(default: $JAX_COORDINATOR_ADDRESS, else the scheduler's)")] = None
    """With --distributed: HOST:PORT at which process 0 coordinates the job."""
    num_processes: Annotated[int | None, tyro.conf.arg(help_behavior_hint="(default: the scheduler's)")] = None
    """With --distributed: how many processes the job has."""
    process_id: Annotated[int | None, tyro.conf.arg(help_behavior_hint="(default: the scheduler's)")] = None
    """With --distributed: this process's index, 0 to --num-processes - 1; process 0 runs on the coordinator's host and writes the results."""
    force: bool = False
    """Write into an --out folder that already holds files: an earlier run's results there are replaced, other files are kept (without it such a folder is refused before the run)."""
    xla_cpu_threads: int = 0
    """Run XLA's CPU work on this many threads (0: one per allowed core, XLA's default), the process keeping all its cores. On the 2-core CPU one thread gives the lower CompTime (a planner for one car), two the shorter run (the batched closed loop)."""
    sample_devices: int = 0
    """Time each planner (CompTime) with its K samples split over this many devices (scan backend; `dualguard.placement.jit_plan(..., sample_devices=...)`). On a CPU, JAX is started with this many CPU devices, one per core: on the 2-core CPU DualGuard's CompTime at K = 1000 fell from about 12.5 to about 8.3 ms. 0 (auto): on a CPU of two cores, one device per core while each keeps at least 25,000 sample steps (K x H / devices; two from K = 1000 at H = 50 or K = 500 at H = 100); on more cores, at most half of them, with at least 12,500 each; one device elsewhere and with --distributed. The closed loop keeps to the devices it has without this option, so every other column is unchanged."""

    def config(self) -> evaluate.EvalConfig:
        """The evaluation these options describe; a bad option is a CommandError naming it."""
        try:
            names = controllers.parse_controllers(self.controllers)
        except ValueError as err:
            raise CommandError(f"--controllers: {err}") from None
        check_brt_grid(self.resolution, self.headings)
        try:
            return evaluate.EvalConfig(
                track=self.track, controllers=names, episodes=self.episodes, laps=self.laps, samples=self.samples,
                horizon=self.horizon, seed=self.seed, k_c=self.k_c, threshold=parse_threshold(self.threshold),
                obs_noise=self.obs_noise, time_limit=self.time_limit, backend=self.backend,
                brt=racing.BrtSettings(model=bicycle_with_disturbance(self.disturbance), resolution=self.resolution,
                                       headings=self.headings),
                randomization=randomize.RandomizationConfig(friction_scale=self.friction, mass_scale=self.mass,
                                                            gain_scale=self.gain, lag_tau=self.lag))
        except ValueError as err:
            raise named(err, OPTION_NAMES) from None

    def run(self) -> int:
        import jax

        if self.distributed and self.sample_devices > 1:
            raise CommandError("--sample-devices times the planners on one host's devices; not with --distributed")
        if not self.distributed:
            refuse_options(self, JOB_OPTIONS, "eval without --distributed", "they describe a multi-process job")
        check_sample_devices(self.sample_devices, (self.samples,), (self.backend,), "--backend")
        if self.distributed:
            join_job(self.coordinator, self.num_processes, self.process_id)
        loop_cpu_devices = ask_sample_devices(self.sample_devices, [(self.samples, self.horizon)],
                                              self._may_split())
        if self.xla_cpu_threads:
            size_xla_cpu_pool(self.xla_cpu_threads)
        cfg = self.config()
        split, loop = self._devices(loop_cpu_devices, cfg.backend)
        out = self.out or pathlib.Path("results") / (
            f"eval-{pathlib.Path(self.track).stem}-{self.seed}-{datetime.datetime.now():%Y%m%d-%H%M%S}")
        check_output_folder(out, self.force)
        result = evaluate.evaluate(cfg, log=lambda m: print(m, file=sys.stderr), loop_devices=loop,
                                   sample_devices=split)
        if result.summary is None:  # a job's process other than 0: one writer, whose files would be replaced
            return 0
        options = {k: (str(v) if isinstance(v, pathlib.Path) else v) for k, v in dataclasses.asdict(self).items()}
        if self.track not in track_names():  # a track file: replayable from any folder
            options["track"] = str(pathlib.Path(self.track).resolve())
        provenance = {
            "options": options,
            "seed": self.seed, "threshold_used": result.planner.filter_threshold,
            "track": {"name": result.setup.track.name, "fingerprint": result.setup.track.fingerprint(),
                      "length_m": result.setup.track.length},
            "brt": {"fingerprint": result.setup.brt.fingerprint, "file": str(result.setup.brt.path),
                    **{k: result.setup.brt.info.get(k) for k in ("converged", "horizon", "max_change", "grid_shape",
                                                                 "safe_fraction")}},
            "planner": {k: v for k, v in dataclasses.asdict(result.planner).items() if k != "model"},
            "model": result.planner.model.params(),
            "versions": versions(), "device": device_description(),
            "closed_loop_devices": len(loop) if loop else len(jax.devices()),
            "created": datetime.datetime.now().isoformat(timespec="seconds"),
        }
        paths = report.write_outputs(result, out, provenance)
        print(report.table_text(result.summary, result.planner.samples, result.planner.horizon))
        print(f"wrote {', '.join(str(p) for p in paths)}")
        return 0

    def _may_split(self) -> bool:
        """Whether auto (``--sample-devices 0``) may split the timed planners' samples."""
        return not self.distributed and self.backend in ("auto", "scan")

    def _devices(self, loop_cpu_devices: int | None, backend: str) -> tuple:
        """``(sample devices or None, closed-loop devices or None for every visible one)``:
        the loop keeps to the CPU devices it would have had if more were asked for."""
        import jax

        split = sample_devices_for(self.sample_devices, self.samples, self.horizon, self._may_split())
        refuse_kernel_split(split, f"--backend {backend}", mppi.resolve_backend(backend), "pass --backend scan")
        on_cpu = loop_cpu_devices is not None and jax.default_backend() == "cpu"
        return split, (tuple(jax.devices()[:loop_cpu_devices]) if on_cpu else None)


def check_output_folder(out: pathlib.Path, force: bool) -> None:
    """Refuses, before the run, an --out that is a file, a folder already holding files
    (unless ``force``), an output name taken by something that is not a file, or a place
    that cannot be written."""
    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise CommandError(f"{out}: --out must be a folder, and this is a file")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise CommandError(f"{out}: folder is not empty; pass --force to replace the results in it "
                           f"(other files are kept), or choose another --out")
    for name in report.REQUIRED_FILES:
        if (out / name).exists() and not (out / name).is_file():
            raise CommandError(f"{out / name}: exists and is not a file; cannot write the {name} output")
    check_writable(out / report.REQUIRED_FILES[0])
