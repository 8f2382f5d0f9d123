"""The ``dualguard`` console script: one command with subcommands.

Each subcommand is a frozen dataclass whose fields are its typed options (their
docstrings are the ``--help`` text) and whose ``run()`` returns the exit code.
User errors print one line and exit with code 2; no tracebacks.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import Annotated, Union

import tyro

from tools import track_tool
from tools.bench_tool import BenchCommand
from tools.brt_tool import BrtCommand
from tools.common import CommandError
from tools.eval_tool import EvalCommand
from tools.nav_tool import NavCommand
from tools.view_tool import ViewCommand


@dataclasses.dataclass(frozen=True)
class TrackCommand:
    """Tracks: generate, import (CSV or mesh), draw with failure set and BRT, export meshes."""

    cmd: tyro.conf.OmitSubcommandPrefixes[Union[
        Annotated[track_tool.TrackNew, tyro.conf.subcommand("new")],
        Annotated[track_tool.TrackImport, tyro.conf.subcommand("import")],
        Annotated[track_tool.TrackShow, tyro.conf.subcommand("show")],
        Annotated[track_tool.TrackExport, tyro.conf.subcommand("export")],
    ]]

    def run(self) -> int:
        return self.cmd.run()


def _commands():
    sub = tyro.conf.subcommand
    return Union[
        Annotated[BrtCommand, sub("brt")],
        Annotated[TrackCommand, sub("track")],
        Annotated[EvalCommand, sub("eval")],
        Annotated[ViewCommand, sub("view")],
        Annotated[NavCommand, sub("nav")],
        Annotated[BenchCommand, sub("bench")],
    ]


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``dualguard`` console script."""
    command = tyro.cli(_commands(), prog="dualguard", args=argv,
                       description="DualGuard MPPI: safe sampling-based control with HJ reachability, "
                                   "and a MuJoCo MJX racing testbed.",
                       # No `cmd` prefix on the options of nested commands (track new, bench planner, ...), so
                       # tyro shows them under "options" rather than a "cmd options" box repeating the description.
                       config=(tyro.conf.OmitSubcommandPrefixes, tyro.conf.OmitArgPrefixes))
    try:
        return int(command.run() or 0)
    except (CommandError, ValueError, OSError, RuntimeError) as err:
        if os.environ.get("DUALGUARD_DEBUG"):
            raise
        print(f"dualguard: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dualguard: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
