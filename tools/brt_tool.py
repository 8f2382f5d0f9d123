"""``dualguard brt NAME``: a track's failure set and time-converged BRT, cached by fingerprint."""

from __future__ import annotations

import dataclasses
import math
import pathlib
import sys
from typing import Annotated, Literal

import numpy as np
import tyro

from dualguard import racing
from dualguard.reach import SolverConfig
from dualguard.track import DEFAULT_TRACK, load_track
from tools.common import CommandError, bicycle_with_disturbance, check_brt_grid, check_writable, dumps, print_table


@dataclasses.dataclass(frozen=True)
class BrtCommand:
    """Build the failure set and the time-converged BRT of a track (kinematic bicycle,
    worst-case disturbance) and write the value file with its fingerprint. A cached file
    is reused only while its fingerprint matches (track geometry, car footprint, dynamics
    bounds, disturbance, grid, solver); a stale one is rebuilt, saying why. A file named
    with --out is the user's: another recipe's is replaced only with --rebuild, and
    anything that is not a value file never."""

    name: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="[NAME]")] = DEFAULT_TRACK
    """Registered track name or a track file."""
    resolution: float = 0.05
    """Grid spacing in x and y, metres."""
    headings: int = 64
    """Grid nodes in heading (periodic)."""
    out: Annotated[pathlib.Path | None, tyro.conf.arg(
        help_behavior_hint="(default: the cache, ~/.cache/dualguard or $DUALGUARD_CACHE)")] = None
    """Value file to write; an existing one of other settings is replaced only with --rebuild."""
    accuracy: Literal["low", "medium", "high", "very_high"] = "medium"
    """hj_reachability scheme."""
    pad: float = 0.0
    """Extra margin added to the footprint radius in the failure set, metres."""
    disturbance: tuple[float, float] = (0.1, 0.1)
    """Bound on the disturbance velocities dx, dy (m/s) the BRT holds against."""
    rebuild: bool = False
    """Solve again even if a matching file exists (and replace an --out file of other settings)."""
    json: bool = False
    """Print the report as JSON."""

    def settings(self) -> racing.BrtSettings:
        check_brt_grid(self.resolution, self.headings)
        if not (math.isfinite(self.pad) and self.pad >= 0):
            raise CommandError(f"--pad must be >= 0, got {self.pad}")
        return racing.BrtSettings(model=bicycle_with_disturbance(self.disturbance), resolution=self.resolution,
                                  headings=self.headings, solver=SolverConfig(accuracy=self.accuracy), pad=self.pad)

    def run(self) -> int:
        settings = self.settings()
        track = load_track(self.name)
        if self.out is not None:
            check_writable(self.out)
        log = (lambda m: print(m, file=sys.stderr)) if self.json else print
        vf = racing.track_brt(track, settings, path=self.out, rebuild=self.rebuild, progress=not self.json, log=log)
        report = dict(vf.info, fingerprint=vf.fingerprint, file=str(vf.path))
        if self.json:
            print(dumps(report))
        else:
            print_table(["", ""], [[k, _fmt(report.get(k))] for k in (
                "track", "grid_shape", "cells", "horizon", "max_change", "converged", "wall_time",
                "safe_fraction", "fingerprint", "file")])
        return 0


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def brt_slices(track, headings_deg=(0.0, 90.0, 180.0, 270.0), settings: racing.BrtSettings = racing.BrtSettings(),
               log=print) -> dict:
    """``{label: (xs, ys, V(x, y, theta_k))}`` for the nearest grid headings (builds the BRT if needed)."""
    vf = racing.track_brt(track, settings, log=log)
    spec, values = vf.grid.spec, vf.grid.values()
    thetas = spec.coordinates(2)
    out = {}
    for deg in headings_deg:
        offsets = np.angle(np.exp(1j * (thetas - math.radians(deg))))
        k = int(np.argmin(np.abs(offsets)))
        # The grid heading, said near the one asked for (270, not -90).
        out[f"heading {deg + math.degrees(offsets[k]):.0f} deg"] = (spec.coordinates(0), spec.coordinates(1),
                                                                    values[:, :, k])
    return out
