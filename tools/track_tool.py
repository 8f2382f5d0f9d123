"""The ``track`` commands: new, import, show, export.

Each command is a frozen dataclass (its field docstrings become ``--help`` through tyro)
with a ``run()`` method, as ``tools/cli.py`` expects, backed by a ``run_*`` function
returning the exit code; :func:`run` dispatches on the type. User errors raise
:class:`~dualguard.track.TrackError` (a ``ValueError``) with a complete one-line message
for the caller to print.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from typing import Callable, Literal

import numpy as np
import tyro

from dualguard.track import (
    DEFAULT_TRACK,
    Track,
    TrackError,
    boundary_meshes,
    generate_track,
    load_file,
    load_track,
    plot_track,
    save_figure,
    save_track,
    surface_mesh,
    tracks_dir,
)
from dualguard.files import atomic_write_bytes
from dualguard.track.io import MESH_SUFFIXES
from tools.common import CommandError, check_writable

BrtSlicesFn = Callable[[Track], dict]
# Most nodes `track show` rasterises for the failure set (a few hundred MB of work arrays).
MAX_RASTER_NODES = 16_000_000


def _check_target(out: pathlib.Path, force: bool) -> pathlib.Path:
    """Refuses to overwrite a shipped track, or any file without ``force``; returns ``out``."""
    given = pathlib.Path(out)
    out = given.resolve()
    if out.parent == tracks_dir().resolve() and out.exists():
        raise TrackError(f"{out}: refusing to overwrite a shipped track; write elsewhere")
    if out.exists() and not force:
        raise TrackError(f"{out}: file exists; pass --force to overwrite")
    if not out.parent.is_dir():
        raise TrackError(f"{out.parent}: no such directory")
    return check_writable(given)


@dataclasses.dataclass(frozen=True)
class TrackNew:
    """Generate a random drivable track and write it as JSON."""

    seed: int
    """Seed of the generator; the same seed gives the same track."""
    out: pathlib.Path
    """Output JSON file."""
    width_min: float = 0.9
    """Least total track width, metres."""
    width_max: float = 1.3
    """Largest total track width, metres."""
    length_min: float = 14.0
    """Shortest accepted lap, metres."""
    length_max: float = 30.0
    """Longest accepted lap, metres."""
    size_x: float = 8.0
    """Width of the box the track must fit, metres."""
    size_y: float = 6.0
    """Height of the box the track must fit, metres."""
    name: str | None = None
    """Track name; default gen_<seed>."""
    force: bool = False
    """Overwrite an existing output file."""

    def run(self) -> int:
        return run_new(self)


def run_new(cfg: TrackNew) -> int:
    """Generates, writes and summarises a track; returns 0."""
    out = _check_target(cfg.out, cfg.force)
    track = generate_track(cfg.seed, size=(cfg.size_x, cfg.size_y), width_range=(cfg.width_min, cfg.width_max),
                           length_range=(cfg.length_min, cfg.length_max), name=cfg.name)
    save_track(track, out)
    print(f"wrote {out}: {track.summary()}")
    return 0


@dataclasses.dataclass(frozen=True)
class TrackImport:
    """Import a track from a CSV (TUM racetrack-database or x,y) or a surface mesh."""

    file: tyro.conf.Positional[pathlib.Path]
    """Input: .csv, or a mesh of the drivable surface (.stl, .obj, .ply, ...)."""
    out: pathlib.Path | None = None
    """Output JSON file; default <stem>.json in the current directory."""
    scale: float = 1.0
    """Multiplies coordinates and widths of a CSV (e.g. 0.1 for a 1/10-scale copy)."""
    width: float | None = None
    """Total width for every point of a CSV, metres after scaling (overrides the file)."""
    name: str | None = None
    """Track name; default the file stem."""
    format: Literal["auto", "tum", "xy"] = "auto"
    """CSV layout: tum (x_m,y_m,w_tr_right_m,w_tr_left_m), xy (x,y[,w_left,w_right]) or auto."""
    spacing: float | None = 0.05
    """Resample the centre line at this spacing (metres); none keeps the CSV points (a mesh then gets 0.05)."""
    clockwise: bool = False
    """Mesh only: drive clockwise (counter-clockwise puts the infield on the left); a CSV drives in its row order."""
    force: bool = False
    """Overwrite an existing output file."""

    def run(self) -> int:
        return run_import(self)


def run_import(cfg: TrackImport) -> int:
    """Imports, validates, writes and summarises a track; nothing is written on failure."""
    src = pathlib.Path(cfg.file)
    out = _check_target(cfg.out or pathlib.Path(f"{src.stem}.json"), cfg.force)
    if src.suffix.lower() in MESH_SUFFIXES:
        if cfg.scale != 1.0 or cfg.width is not None or cfg.format != "auto":
            raise TrackError(f"{src}: scale, width and format apply to CSV files only")
        spacing = 0.05 if cfg.spacing is None else cfg.spacing
        track = load_file(src, name=cfg.name, clockwise=cfg.clockwise, spacing=spacing)
    elif src.suffix.lower() == ".csv":
        if cfg.clockwise:
            raise TrackError(f"{src}: clockwise applies to mesh files only; a CSV track drives in the order of "
                             f"its rows (reverse them to drive the other way)")
        track = load_file(src, format=cfg.format, scale=cfg.scale, width=cfg.width, name=cfg.name,
                          spacing=cfg.spacing)
    else:
        raise TrackError(f"{src}: cannot import {src.suffix or 'a file without suffix'}; use .csv or "
                         f"one of {', '.join(MESH_SUFFIXES)}")
    save_track(track, out)
    print(f"wrote {out}: {track.summary()}")
    return 0


@dataclasses.dataclass(frozen=True)
class TrackShow:
    """Draw a track, its failure set and its BRT's zero level at several headings as one picture
    (the BRT is built and cached first if needed)."""

    name: tyro.conf.Positional[str] = DEFAULT_TRACK
    """Registered track name or a track file."""
    out: pathlib.Path = pathlib.Path("track.png")
    """Output image (.png, .pdf or .svg); replaced if it exists."""
    failure: bool = True
    """Shade the failure set (off the track)."""
    brt: bool = True
    """Draw the BRT zero level at each of --headings."""
    headings: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    """Headings (degrees) of the BRT slices."""
    resolution: float = 0.05
    """Grid spacing of the failure set, metres."""

    def run(self, *, brt_slices_fn: BrtSlicesFn | None = None) -> int:
        if brt_slices_fn is None and self.brt:
            from tools.brt_tool import brt_slices

            def brt_slices_fn(track):
                return brt_slices(track, self.headings)

        return run_show(self, brt_slices_fn=brt_slices_fn)


def run_show(cfg: TrackShow, *, brt_slices_fn: BrtSlicesFn | None = None) -> int:
    """Draws the track to ``cfg.out``.

    Args:
      cfg: the command options.
      brt_slices_fn: optional hook, ``track -> {label: (xs (nx,), ys (ny,), values (nx,
        ny))}``, whose zero levels are drawn (e.g. BRT slices at a few headings).
    """
    if not (math.isfinite(cfg.resolution) and cfg.resolution > 0):
        raise CommandError(f"--resolution must be a positive number of metres, got {cfg.resolution!r}")
    if not all(math.isfinite(h) for h in cfg.headings):
        raise CommandError(f"--headings must be finite angles in degrees, got {cfg.headings!r}")
    check_writable(cfg.out)
    track = load_track(cfg.name)
    failure = None
    if cfg.failure:
        lo, hi = track.bounds
        lo, hi = lo - 0.5, hi + 0.5
        shape = ((hi - lo) / cfg.resolution).astype(int) + 1
        if int(np.prod(shape)) > MAX_RASTER_NODES:
            raise CommandError(f"--resolution {cfg.resolution:g} m would shade {shape[0]} x {shape[1]} nodes, "
                               f"more than {MAX_RASTER_NODES:,}; use a coarser one")
        grid = track.rasterize(lo, (cfg.resolution, cfg.resolution), shape)
        xs = lo[0] + cfg.resolution * np.arange(shape[0])
        ys = lo[1] + cfg.resolution * np.arange(shape[1])
        failure = (xs, ys, grid["boundary_distance"] < 0)
    fig = plot_track(track, failure_mask=failure, brt_slices=brt_slices_fn(track) if brt_slices_fn else None)
    out = save_figure(fig, cfg.out)
    print(f"wrote {out}: {track.summary()}")
    return 0


@dataclasses.dataclass(frozen=True)
class TrackExport:
    """Write the surface and boundary-wall meshes of a track (for MJCF or a viewer)."""

    name: tyro.conf.Positional[str] = DEFAULT_TRACK
    """Registered track name or a track file."""
    out_dir: pathlib.Path = pathlib.Path(".")
    """Directory for <name>_surface, <name>_wall_left and <name>_wall_right."""
    format: Literal["stl", "obj"] = "stl"
    """Mesh file format."""
    force: bool = False
    """Overwrite existing files."""

    def run(self) -> int:
        return run_export(self)


def run_export(cfg: TrackExport) -> int:
    """Writes the three meshes; returns 0."""
    track = load_track(cfg.name)
    left, right = boundary_meshes(track)
    meshes = {"surface": surface_mesh(track), "wall_left": left, "wall_right": right}
    paths = {k: _check_target(pathlib.Path(cfg.out_dir) / f"{track.name}_{k}.{cfg.format}", cfg.force)
             for k in meshes}
    for k, mesh in meshes.items():
        data = mesh.export(file_type=cfg.format)
        atomic_write_bytes(paths[k], data if isinstance(data, bytes) else data.encode("utf-8"))
    print(f"wrote {', '.join(str(p) for p in paths.values())}: {track.summary()}")
    return 0


Command = TrackNew | TrackImport | TrackShow | TrackExport


def run(cfg: Command, *, brt_slices_fn: BrtSlicesFn | None = None) -> int:
    """Runs the command that ``cfg`` describes; returns its exit code."""
    if isinstance(cfg, TrackNew):
        return run_new(cfg)
    if isinstance(cfg, TrackImport):
        return run_import(cfg)
    if isinstance(cfg, TrackShow):
        return run_show(cfg, brt_slices_fn=brt_slices_fn)
    if isinstance(cfg, TrackExport):
        return run_export(cfg)
    raise TypeError(f"not a track command: {cfg!r}")
