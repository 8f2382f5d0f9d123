"""``dualguard bench``: benchmarks that print JSON, variants side by side in one run."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Union

import tyro

from tools.bench_brt import BrtBench
from tools.bench_planner import PlannerBench
from tools.bench_sim import SimBench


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
