"""Racing on a track: the paper's cost (13), the failure set and the track's BRT.

The planner never projects onto the centre line inside its rollouts: the track is
rasterised once onto a 2-D field (signed boundary distance ``l`` and centre-line
distance), so every rollout step is one bilinear lookup, on the CPU and inside the
fused GPU kernel alike.

The car's footprint is covered by a disc of radius ``footprint_radius`` centred
``footprint_offset`` ahead of the rear axle (the state's reference point), so the
failure set is ``l(x + c cos theta, y + c sin theta) <= r``: a set in ``(x, y, theta)``.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import shlex
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from dualguard import mppi, reach
from dualguard.cache import cached_path, cached_value_file
from dualguard.dynamics import KinematicBicycle, coerce_number_fields
from dualguard.grid import GridField, GridSpec, ValueGrid
from dualguard.reach import SolverConfig, solve_brt
from dualguard.track import Track, load_track
from dualguard.value_file import ValueFile, check_fingerprint, fingerprint, load_value_file

OUTSIDE_CENTER_DISTANCE = 10.0


def _static(**kw):
    return dataclasses.field(metadata=dict(static=True), **kw)


@dataclasses.dataclass(frozen=True)
class Footprint:
    """The disc covering the car: radius and offset ahead of the rear axle (metres)."""

    radius: float = 0.20
    offset: float = 0.1175

    def __post_init__(self):
        coerce_number_fields(self, ("radius", "offset"))
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"footprint radius must be positive, got {self.radius!r}")
        if not (math.isfinite(self.offset) and self.offset >= 0):
            raise ValueError(f"footprint offset must be >= 0, got {self.offset!r}")

    def center_parts(self, x):
        return (x[0] + self.offset * jnp.cos(x[2]), x[1] + self.offset * jnp.sin(x[2]))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RacingTask:
    """The paper's racing cost (13) on a rasterised track, as a planner task.

    ``stage_cost = (v_max - V)^2 + k_c * d_center``; the method-specific penalty ``P`` is
    the planner's cost source. ``failure_margin = l(footprint centre) - r``.

    Attributes:
        field: 2-D field with channels (signed boundary distance, centre-line distance).
        v_max: target speed (m/s).
        k_c: weight of the distance from the centre line.
        footprint: the car's covering disc.
    """

    field: GridField
    v_max: float = _static(default=1.4)
    k_c: float = _static(default=5.0)
    footprint: Footprint = _static(default=Footprint())

    def failure_margin(self, x):
        l, = self.field.lookup_parts(self.footprint.center_parts(x), channels=(0,))
        return l - self.footprint.radius

    def center_distance(self, x):
        d, = self.field.lookup_parts(self.footprint.center_parts(x), channels=(1,))
        return d

    def stage_cost(self, x, u):
        return (self.v_max - u[0]) ** 2 + self.k_c * self.center_distance(x)

    def terminal_cost(self, x):
        return jnp.zeros_like(x[0])


def track_field(track: Track, spec2d: GridSpec) -> GridField:
    """Rasterises ``track`` onto a 2-D grid: channels (boundary distance, centre-line distance)."""
    r = track.rasterize(np.asarray(spec2d.lo), np.asarray(spec2d.spacing), np.asarray(spec2d.shape))
    values = np.stack([r["boundary_distance"], r["centerline_distance"]], -1)
    return GridField.from_channels(spec2d, values, outside=(-1.0, OUTSIDE_CENTER_DISTANCE))


def check_grid_settings(resolution: float, headings: int) -> None:
    """The rules :func:`brt_grid` puts on its spacing and heading count, which need no
    track (a command checks them before loading one); a ValueError naming the setting."""
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be a positive number of metres, got {resolution!r}")
    if not isinstance(headings, int) or headings < 4:
        raise ValueError(f"headings must be an integer >= 4, got {headings!r}")


def brt_grid(track: Track, resolution: float = 0.05, headings: int = 64, margin: float = 0.4) -> GridSpec:
    """The BRT grid: the track's bounding box plus ``margin``, ``resolution`` metres, theta periodic."""
    check_grid_settings(resolution, headings)
    lo = track.bounds[0] - margin
    hi = track.bounds[1] + margin
    shape = tuple(int(math.ceil((h - l) / resolution)) + 1 for l, h in zip(lo, hi))
    cells = shape[0] * shape[1] * headings
    if cells > reach.MAX_GRID_NODES:
        raise ValueError(f"a BRT of {track.name} at {resolution:g} m and {headings} headings would have "
                         f"{shape[0]} x {shape[1]} x {headings} = {cells:,} cells, more than {reach.MAX_GRID_NODES:,}; "
                         f"use a coarser resolution or fewer headings")
    hi = lo + resolution * (np.asarray(shape) - 1)
    return GridSpec.from_bounds((lo[0], lo[1], -math.pi), (hi[0], hi[1], math.pi), shape + (headings,),
                                (False, False, True))


def field_spec(spec3d: GridSpec) -> GridSpec:
    """The planar part of a BRT grid (the task field uses the same x-y nodes)."""
    return GridSpec(spec3d.lo[:2], spec3d.spacing[:2], spec3d.shape[:2], (False, False))


def failure_values(track: Track, spec: GridSpec, footprint: Footprint) -> np.ndarray:
    """``l(x, y, theta) - r`` at the nodes of a 3-D grid, exact (not interpolated)."""
    from dualguard.track import signed_distance

    geom = track.to_jax()
    nodes = spec.nodes()
    th = nodes[..., 2]
    cx = nodes[..., 0] + footprint.offset * np.cos(th)
    cy = nodes[..., 1] + footprint.offset * np.sin(th)
    xy = jnp.asarray(np.stack([cx, cy], -1).reshape(-1, 2), jnp.float32)
    chunk = 1 << 18
    out = [np.asarray(signed_distance(geom, xy[i:i + chunk])) for i in range(0, xy.shape[0], chunk)]
    return (np.concatenate(out).reshape(spec.shape) - footprint.radius).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class BrtSettings:
    """What goes into a track's BRT besides the track itself."""

    model: KinematicBicycle = KinematicBicycle()
    footprint: Footprint = Footprint()
    resolution: float = 0.05
    headings: int = 64
    solver: SolverConfig = SolverConfig()
    pad: float = 0.0

    def __post_init__(self):
        coerce_number_fields(self, ("resolution", "pad"))

    def recipe(self, track: Track) -> dict:
        spec = brt_grid(track, self.resolution, self.headings)
        return {"kind": "track_brt", "algorithm": reach.BRT_ALGORITHM,
                "solver_library": reach.SOLVER_LIBRARY, "track": track.fingerprint(),
                "model": self.model.reach_params(),
                "footprint": dataclasses.asdict(self.footprint), "grid": spec.to_dict(),
                "solver": dataclasses.asdict(self.solver), "pad": self.pad}


def settings_from_recipe(recipe: dict) -> BrtSettings:
    """The :class:`BrtSettings` a track's BRT was built with, from the recipe its value file
    stores (:meth:`BrtSettings.recipe`).

    Raises:
        ValueError: the recipe is not that of a track BRT, or its settings are invalid.
    """
    from dualguard.dynamics import model_from_params

    if not isinstance(recipe, dict) or recipe.get("kind") != "track_brt":
        raise ValueError(f"not the recipe of a track BRT (kind {recipe.get('kind') if isinstance(recipe, dict) else None!r})")
    try:
        spec = GridSpec.from_dict(recipe["grid"])
        model = model_from_params(recipe["model"])
        if not isinstance(model, KinematicBicycle):
            raise ValueError(f"a track BRT is of the kinematic bicycle, this one of {type(model).__name__}")
        # The spacing brt_grid computes from the resolution, printed back as given.
        resolution = float(f"{spec.spacing[0]:.12g}")
        return BrtSettings(model=model, footprint=Footprint(**recipe["footprint"]), resolution=resolution,
                           headings=spec.shape[2], solver=SolverConfig(**recipe["solver"]), pad=recipe["pad"])
    except (KeyError, TypeError, IndexError) as err:
        raise ValueError(f"incomplete track BRT recipe ({type(err).__name__}: {err})") from err


def solve_track_brt(track: Track, settings: BrtSettings, progress: bool = True) -> tuple[ValueGrid, dict]:
    """Builds the failure set and solves its time-converged BRT; returns the grid and a report."""
    spec = brt_grid(track, settings.resolution, settings.headings)
    failure = failure_values(track, spec, settings.footprint)
    on_track = failure > 0
    if not on_track.any():
        raise ValueError(f"{track.source or track.name}: no node of the BRT grid puts the car's footprint "
                         f"(radius {settings.footprint.radius:g} m) on the track")
    values, report = solve_brt(settings.model, spec, failure - settings.pad, settings.solver,
                               progress=progress, label=f"BRT {track.name}")
    info = dict(report.to_dict(), track=track.name, safe_fraction=float(np.mean(values[on_track] > 0)),
                on_track_cells=int(on_track.sum()))
    return ValueGrid.from_values(spec, values), info


def fingerprint_of(track: Track, settings: BrtSettings) -> str:
    """The fingerprint a value file for ``track`` with ``settings`` must carry."""
    return fingerprint(settings.recipe(track))


def _settings_off_the_command(settings: BrtSettings) -> list[str]:
    """The fields of ``settings`` that ``dualguard brt`` has no option for and that differ
    from the defaults it builds with (``model.wheelbase``, ``footprint.radius``, ...)."""
    command_side = {"model": KinematicBicycle(disturbance_max=settings.model.disturbance_max),
                    "footprint": Footprint(), "solver": SolverConfig(accuracy=settings.solver.accuracy)}
    return [f"{part}.{f.name}" for part, default in command_side.items() for f in dataclasses.fields(default)
            if getattr(getattr(settings, part), f.name) != getattr(default, f.name)]


def rebuild_hint(track: Track, settings: BrtSettings, path: pathlib.Path | None = None) -> str:
    """How to build this BRT: the ``dualguard brt`` command (the track by its shipped name,
    or by the file it was read from; ``--out path --rebuild`` with a ``path``), or, for
    settings that command cannot give, the library call and the settings it lacks."""
    from dualguard.track import track_names, tracks_dir

    off = _settings_off_the_command(settings)
    if off:
        where = f", path={str(path)!r}" if path is not None else ""
        return (f"racing.track_brt(track, settings{where}, rebuild=True) in Python (`dualguard brt` has no "
                f"option for {', '.join(off)})")

    where = track.name
    source = pathlib.Path(track.source) if track.source else None
    if source is not None and source.is_file() and source.resolve() != (tracks_dir() / f"{track.name}.json").resolve():
        where = shlex.quote(str(source.resolve()))
    elif track.name not in track_names():
        where = shlex.quote(track.name)
    dx, dy = settings.model.disturbance_max
    hint = (f"dualguard brt {where} --resolution {settings.resolution} --headings {settings.headings}"
            f" --disturbance {dx:g} {dy:g}")
    if settings.solver.accuracy != SolverConfig().accuracy:
        hint += f" --accuracy {settings.solver.accuracy}"
    if settings.pad:
        hint += f" --pad {settings.pad!r}"
    if path is not None:
        hint += f" --out {shlex.quote(str(path))} --rebuild"
    return hint


def track_brt(track: Track, settings: BrtSettings = BrtSettings(), path: pathlib.Path | None = None,
              rebuild: bool = False, build: bool = True, progress: bool = True,
              log: Callable[[str], None] = print, loaded: ValueFile | None = None) -> ValueFile:
    """The cached BRT of ``track`` (built if missing or stale when ``build``, else refused).

    Args:
        loaded: the value file at ``path``, already read (without ``build``): checked
            instead of read again, so what the caller read of it is what is used.
    """
    recipe = settings.recipe(track)
    if not build:
        hint = rebuild_hint(track, settings, path)
        if loaded is not None:
            check_fingerprint(loaded.path, loaded.fingerprint, fingerprint(recipe), hint)
            return loaded
        path = path if path is not None else cached_path(f"brt-{track.name}", recipe)
        return load_value_file(path, expected_fingerprint=fingerprint(recipe), rebuild_hint=hint)

    def make():
        log(f"building the BRT of {track.name} ({brt_grid(track, settings.resolution, settings.headings).size} cells)")
        return solve_track_brt(track, settings, progress)

    return cached_value_file(f"brt-{track.name}", recipe, make, path=path, rebuild=rebuild, log=log)


def auto_threshold(guard: ValueGrid, model: KinematicBicycle, dt: float) -> float:
    """The filter threshold of ``--threshold auto``: one control step's worst fall of ``V``
    plus the grid's error (:func:`dualguard.filters.recommended_threshold`), to 4 decimals."""
    from dualguard import filters

    return round(filters.recommended_threshold(guard, model, dt), 4)


def default_planner(model: KinematicBicycle = KinematicBicycle(), **overrides) -> mppi.MPPIConfig:
    """Planner settings for racing (the paper's 1000 samples x 100 steps at 50 Hz); the warm
    start is 1 m/s straight ahead, moved into the model's control box if that lies outside it."""
    lo, hi = model.control_bounds()
    start = tuple(float(v) for v in np.clip((1.0, 0.0), lo, hi))
    settings = dict(model=model, samples=1000, horizon=100, dt=0.02, temperature=0.5, noise_std=(0.25, 0.3),
                    filter_threshold=0.06, penalty=500.0, shield_weight=500.0, shield_gamma=0.2,
                    initial_control=start)
    settings.update(overrides)
    return mppi.MPPIConfig(**settings)


@dataclasses.dataclass(frozen=True)
class RacingSetup:
    """Everything a racing run needs, loaded once on the host."""

    track: Track
    guard: ValueGrid
    task: RacingTask
    base_config: mppi.MPPIConfig
    brt: ValueFile


def load_setup(track_name: str = "rc_lab", settings: BrtSettings = BrtSettings(), brt_path=None,
               build: bool = True, log: Callable[[str], None] = print, loaded_brt: ValueFile | None = None,
               **planner) -> RacingSetup:
    """Loads the track, its BRT (cached) and the racing task.

    The planner settings (``base_config``) are :func:`default_planner`'s with ``planner``'s
    overrides; unless those name ``filter_threshold``, its threshold is
    :func:`auto_threshold` of this BRT, the one that keeps filtered runs out of ``V < 0``.
    ``loaded_brt``: the file at ``brt_path``, already read (see :func:`track_brt`).
    """
    track = load_track(track_name)
    vf = track_brt(track, settings, path=brt_path, build=build, log=log, loaded=loaded_brt)
    warning = reach.convergence_warning(vf.info, f"the BRT of {track.name}")
    if warning:
        log(warning)
    field = track_field(track, field_spec(vf.grid.spec))
    task = RacingTask(field, v_max=settings.model.speed_range[1], footprint=settings.footprint)
    base = default_planner(settings.model, **planner)
    if "filter_threshold" not in planner:
        base = base.with_(filter_threshold=auto_threshold(vf.grid, base.model, base.dt))
    return RacingSetup(track, vf.grid, task, base, vf)
