"""Small helpers shared by the command-line tools."""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import platform
import statistics
import sys
import tempfile
from typing import Iterable, Mapping

import numpy as np

from dualguard.dynamics import KinematicBicycle
from dualguard.files import finite_or_none
from dualguard.mppi import check_backend


class CommandError(Exception):
    """A user-facing failure: printed as one line, exit code 2."""


def check_writable(path: pathlib.Path) -> pathlib.Path:
    """Fails before any work, with a CommandError naming ``path``, unless a file can be
    written there: ``path`` must not be a folder, and the nearest folder above it that
    exists must take a temporary file. Missing folders are not created here (a run that
    fails later leaves none behind); the writer creates them. Returns ``path``."""
    path = pathlib.Path(path)
    if path.is_dir():
        raise CommandError(f"{path}: is a folder, not a file")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise CommandError(f"{path}: cannot write here ({folder} is not a folder)")
    try:
        with tempfile.NamedTemporaryFile(prefix=f".{path.name}.", suffix=".probe", dir=folder):
            pass
    except OSError as err:
        raise CommandError(f"{path}: cannot write here ({err.strerror or err})") from None
    return path


def check_new_file(path: pathlib.Path, force: bool) -> pathlib.Path:
    """:func:`check_writable`, and a CommandError for a file that exists unless ``force``
    (for outputs a user would not want replaced by accident, such as results). Returns ``path``."""
    path = pathlib.Path(path)
    if path.is_file() and not force:
        raise CommandError(f"{path}: file exists; pass --force to overwrite")
    return check_writable(path)


def given_options(command, options: Mapping[str, str]) -> list[str]:
    """The ``options`` (field -> option) of the command dataclass ``command`` that are set
    to other than their defaults, as option names in ``options``' order."""
    defaults = {f.name: f.default for f in dataclasses.fields(command)}
    return [option for field, option in options.items() if getattr(command, field) != defaults[field]]


def refuse_options(command, options: Mapping[str, str], mode: str, why: str) -> None:
    """One line naming the ``options`` (field -> option) of ``command`` given other than
    their default, which ``mode`` does not use (``why``)."""
    given = given_options(command, options)
    if given:
        raise CommandError(f"{mode} takes no {' or '.join(given)} ({why})")


def named(err: Exception, options: Mapping[str, str], error: type[Exception] = CommandError) -> Exception:
    """``err`` (one line) as an ``error``, with the library field name it starts with
    (``k_c``) replaced by the command-line option that sets it (``options["k_c"]`` = ``--k-c``)."""
    text = str(err)
    for field, option in options.items():
        if text.startswith(field + " "):
            return error(option + text[len(field):])
    return error(text)


def check_brt_grid(resolution: float, headings: int) -> None:
    """:func:`dualguard.racing.check_grid_settings` as a CommandError naming --resolution or
    --headings, before any track or BRT work."""
    from dualguard import racing

    try:
        racing.check_grid_settings(resolution, headings)
    except ValueError as err:
        raise named(err, {"resolution": "--resolution", "headings": "--headings"}) from None


def check_at_least(option: str, values: tuple[int, ...], low: int = 1) -> None:
    """Refuses (one line naming ``option``) an empty ``values`` or a value below ``low``."""
    check_some(option, values)
    for v in values:
        if v < low:
            raise CommandError(f"{option} must be at least {low}, got {v}")


def check_blocks(blocks: tuple[int, ...]) -> None:
    """Refuses (one line) a ``--blocks`` value that is not a power of two."""
    for b in blocks:
        if b < 1 or b & (b - 1):
            raise CommandError(f"--blocks takes powers of two, got {b}")


def check_backend_option(option: str, backend: str) -> None:
    """:func:`dualguard.mppi.check_backend` as one line naming ``option``."""
    try:
        check_backend(backend)
    except ValueError as err:
        raise CommandError(f"{option}: {err}") from None


def check_some(option: str, values: tuple) -> None:
    """Refuses (one line naming ``option``) an empty ``values``."""
    if not values:
        raise CommandError(f"{option} needs at least one value")


def parse_threshold(text: str) -> float | None:
    """``"auto"`` -> None, else a finite float."""
    if text.strip().lower() == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        raise CommandError(f"--threshold must be 'auto' or a number, got {text!r}") from None
    if not math.isfinite(value):
        raise CommandError(f"--threshold must be finite, got {text!r}")
    return value


def bicycle_with_disturbance(bound: tuple[float, float]) -> KinematicBicycle:
    """The default bicycle with the disturbance bound ``(dx, dy)`` of a ``--disturbance`` option."""
    try:
        return KinematicBicycle(disturbance_max=tuple(float(b) for b in bound))
    except ValueError as e:
        raise CommandError(f"--disturbance: {e}") from None


def versions() -> dict:
    """Versions of the packages that shape the results."""
    import importlib.metadata as md

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("dualguard", "jax", "jaxlib", "numpy", "mujoco", "mujoco-mjx", "hj-reachability", "trimesh", "viser"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def device_description() -> dict:
    import jax

    from tools.devices import usable_cores

    dev = jax.devices()[0]
    return {"backend": jax.default_backend(), "device": getattr(dev, "device_kind", str(dev)),
            "device_count": jax.device_count(), "cpu_count": usable_cores()}


def mean_se(values: Iterable[float]) -> tuple[float, float]:
    v = [float(x) for x in values]
    if not v:
        return float("nan"), float("nan")
    if len(v) == 1:
        return v[0], float("nan")
    return statistics.fmean(v), statistics.stdev(v) / math.sqrt(len(v))


def print_table(headers: list[str], rows: list[list[str]], stream=None) -> None:
    """Prints ``rows`` under ``headers`` in aligned columns, to ``stream`` (default: the
    ``sys.stdout`` of the moment, not of import time)."""
    stream = stream or sys.stdout
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    line = "  ".join(h.ljust(w) for h, w in zip(headers, widths))
    print(line, file=stream)
    print("  ".join("-" * w for w in widths), file=stream)
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)), file=stream)


def json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, pathlib.Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def dumps(obj, **kw) -> str:
    """Strict JSON (NaN becomes null)."""
    return json.dumps(finite_or_none(obj), default=json_default, allow_nan=False, **kw)
