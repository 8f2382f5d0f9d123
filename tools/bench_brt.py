"""``dualguard bench brt``: wall time of a track's BRT from scratch."""

from __future__ import annotations

import dataclasses
from typing import Literal

from dualguard.track import load_track
from tools.common import check_at_least, check_brt_grid, check_some, device_description, dumps, print_table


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

        check_some("--tracks", self.tracks)
        check_at_least("--repeats", (self.repeats,), 2)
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
