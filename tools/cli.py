"""The ``dualguard`` console script: one command with subcommands.

Each subcommand is a frozen dataclass whose fields are its typed options (their
docstrings are the ``--help`` text) and whose ``run()`` returns the exit code.
User errors print one line and exit with code 2; no tracebacks.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import typing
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


def _subcommands(union) -> dict:
    """``{word: command class}`` of a union of ``Annotated[cls, tyro.conf.subcommand(word)]``."""
    return {conf.name: cls for cls, conf in map(typing.get_args, typing.get_args(union))}


def _nested(cls) -> dict | None:
    """The subcommands of a group command (``track``, ``bench``), else None."""
    hint = typing.get_type_hints(cls, include_extras=True).get("cmd")
    return None if hint is None else _subcommands(typing.get_args(hint)[0])


def _parse(argv: list[str]):
    """The command object for ``argv``.

    The words of a command (``eval``, ``track``, ``bench planner``) select its class,
    which is parsed on its own under a ``prog`` of those words, so that tyro's errors
    point to that command's ``--help``. With no command word (``--help``, a typo) the
    whole tree is parsed, and its errors list the commands.
    """
    config = (tyro.conf.OmitSubcommandPrefixes, tyro.conf.OmitArgPrefixes)
    target, options, depth = None, _subcommands(_commands()), 0
    while options is not None and depth < len(argv) and argv[depth] in options:
        target = options[argv[depth]]
        options, depth = _nested(target), depth + 1
    if target is not None:
        return tyro.cli(target, prog=" ".join(["dualguard", *argv[:depth]]), args=argv[depth:], config=config)
    return tyro.cli(_commands(), prog="dualguard", args=argv,
                    description="DualGuard MPPI: safe sampling-based control with HJ reachability, "
                                "and a MuJoCo MJX racing testbed.",
                    # No `cmd` prefix on the options of nested commands (track new, bench planner, ...), so
                    # tyro shows them under "options" rather than a "cmd options" box repeating the description.
                    config=config)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``dualguard`` console script."""
    command = _parse(sys.argv[1:] if argv is None else list(argv))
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
