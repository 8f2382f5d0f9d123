"""The CPU cores and devices a command runs on: pinning, XLA's CPU thread pool, the
devices one car's samples split over, and the multi-process job an evaluation joins
(``--cpu-cores``, ``--xla-cpu-threads``, ``--sample-devices``, ``--distributed``). Each
must take effect before JAX starts, so commands call these first."""

from __future__ import annotations

import os
import pathlib
import re
import sys
from typing import Iterable

from tools.common import CommandError, check_at_least

SAMPLE_STEPS_PER_DEVICE = 25_000
"""``--sample-devices 0`` (auto) leaves each device at least this many of a plan's sample
steps (K x H over the devices) on a CPU of one or two cores. On the 2-core CPU two
devices planned a racing car faster than one from K x H = 50,000 (K = 1000 at H = 50,
K = 500 at H = 100), about as fast at 25,000 (K = 500, H = 50; K = 250, H = 100: faster
one stop, slower another), and slower below, where their dispatch and all-reduces
outweigh halving the rollout; the planar navigation's planner split as slower at
K = 500, H = 50 and faster at K = 1000, H = 50 (docs/benchmarks.md)."""

MANY_CORE_SAMPLE_STEPS_PER_DEVICE = 12_500
"""The same on more than two cores, where auto also keeps to half of them
(:func:`auto_sample_devices`). On a 16-core host, all its cores or 4 of them, two
devices planned K = 250, H = 100 (12,500 sample steps each) faster than one, and on all
16 K = 1000, H = 100 over 8 devices faster than over 4 (docs/benchmarks.md, "The split
on more than two cores")."""


def _jax_started() -> bool:
    """Whether JAX has created its backends (after which its CPU device count is fixed)."""
    import jax

    return jax._src.xla_bridge.backends_are_initialized()


def usable_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def auto_sample_devices(samples: int, horizon: int, cores: int, devices: int | None = None) -> int:
    """What ``--sample-devices 0`` (auto) splits a plan of ``samples`` and ``horizon`` over
    on ``cores`` usable cores (and at most ``devices``, those JAX has, where given): the
    most that split the samples evenly, each with at least :data:`SAMPLE_STEPS_PER_DEVICE`
    sample steps on one or two cores, else 1. On more cores, at most half of them (two at
    least), each with at least :data:`MANY_CORE_SAMPLE_STEPS_PER_DEVICE`: there a device
    per core was no faster per call than half as many, and slower from 8 cores, the
    host's dispatch competing with the rollouts (DualGuard at K = 1000, H = 100: 8.4-8.5
    against 8.0-9.8 ms on 4 cores, 7.0-7.3 against 5.4-5.8 on 8; at K = 4000 on 16,
    14.4-15.3 against 10.8-11.7)."""
    if cores <= 2:
        most, steps_each = cores, SAMPLE_STEPS_PER_DEVICE
    else:
        most, steps_each = max(2, cores // 2), MANY_CORE_SAMPLE_STEPS_PER_DEVICE
    if devices is not None:
        most = min(most, devices)
    n = max(1, min(most, samples * horizon // steps_each))
    while samples % n:
        n -= 1
    return n


def ask_sample_devices(requested: int, plans: Iterable[tuple[int, int]], may_split: bool = True) -> int | None:
    """Has JAX start its CPU with the devices ``--sample-devices`` needs: ``requested``
    (:func:`ask_cpu_devices`), or for 0 (auto) as many as the largest of the ``plans``
    (``(samples, horizon)`` pairs) splits over on this process's cores. Auto asks nothing
    where ``may_split`` is false or JAX has started already (it then keeps to the devices
    there are).

    Returns:
        What :func:`ask_cpu_devices` returns: ``None`` where nothing was asked, else the
        CPU devices the rest of the run (a closed loop) keeps to.
    """
    if requested:
        return ask_cpu_devices(requested)
    if not may_split or _jax_started():
        return None
    return ask_cpu_devices(max(auto_sample_devices(k, h, usable_cores()) for k, h in plans))


def sample_devices_for(requested: int, samples: int, horizon: int, may_split: bool = True) -> tuple | None:
    """After JAX starts, the devices one plan of ``samples`` and ``horizon`` splits over
    (``None``: one): the first ``requested`` (:func:`first_devices`), or for 0 (auto) the
    CPU devices :func:`auto_sample_devices` picks for this process's cores from those there
    are; none off a CPU, or where ``may_split`` is false."""
    import jax

    if requested:
        return first_devices(requested)
    if not may_split or jax.default_backend() != "cpu":
        return None
    return first_devices(auto_sample_devices(samples, horizon, usable_cores(), len(jax.devices())))


def _cores_for(n: int, option: str) -> tuple[list[int], list[int]]:
    """The process's allowed cores and the first ``n`` of them, checked before JAX starts."""
    if not hasattr(os, "sched_setaffinity"):
        raise CommandError(f"{option} needs a system with CPU affinity (Linux)")
    if _jax_started():
        raise CommandError(f"{option} must take effect before JAX starts; it started already")
    allowed = sorted(os.sched_getaffinity(0))
    if not 1 <= n <= len(allowed):
        raise CommandError(f"{option} must be between 1 and {len(allowed)}, got {n}")
    return allowed, allowed[:n]


def pin_cores(n: int, option: str = "--cpu-cores") -> None:
    """Restricts this process to its first ``n`` allowed cores; must run before JAX
    creates its CPU client (the first array), which reads the allowed cores once."""
    os.sched_setaffinity(0, _cores_for(n, option)[1])


def size_xla_cpu_pool(n: int, option: str = "--xla-cpu-threads") -> None:
    """Creates JAX's CPU client with ``n`` XLA worker threads, the process keeping all its cores.

    XLA sizes its CPU thread pool from the cores the process may use when JAX creates the
    client. This allows only the first ``n`` while the client (and any GPU client) is
    created, then gives every thread of the process all of them back, so nothing stays
    pinned. Must run before JAX creates its CPU client (the first array).
    """
    import jax

    allowed, first = _cores_for(n, option)
    os.sched_setaffinity(0, first)
    try:
        jax.devices()
    finally:
        for task in pathlib.Path("/proc/self/task").iterdir():
            try:
                os.sched_setaffinity(int(task.name), allowed)
            except (ProcessLookupError, ValueError):
                pass


def ask_cpu_devices(n: int, option: str = "--sample-devices") -> int | None:
    """Has JAX start its CPU as at least ``n`` devices, so that ``n`` of them can share one
    car's samples (:func:`dualguard.placement.sample_split`); must run before JAX starts, unless
    it started with ``n`` CPU devices or more.

    Returns:
        ``None`` for ``n == 1`` (nothing asked); else the CPU devices JAX would have had
        without this (``jax_num_cpu_devices``, else XLA_FLAGS'
        ``--xla_force_host_platform_device_count``, else 1; all of them if it had
        started already): the ones the rest of the run keeps to.
    """
    import jax

    if n < 1:
        raise CommandError(f"{option} must be at least 1, got {n}")
    if n == 1:
        return None
    if _jax_started():
        try:
            started = len(jax.devices("cpu"))
        except RuntimeError:  # JAX_PLATFORMS without the CPU
            started = 0
        if started < n:
            raise CommandError(f"{option} must take effect before JAX starts; it started already, "
                               f"with {started} CPU device(s)")
        return started
    asked = re.search(r"--xla_force_host_platform_device_count=(\d+)", os.environ.get("XLA_FLAGS", ""))
    before = jax.config.jax_num_cpu_devices
    before = before if before > 0 else int(asked.group(1)) if asked else 1
    jax.config.update("jax_num_cpu_devices", max(n, before))
    return before


def check_sample_devices(n: int, samples: Iterable[int], backends: Iterable[str] = (),
                         backend_option: str = "--backend") -> None:
    """Refuses (one line, before JAX starts) a ``--sample-devices`` that ``K`` in ``samples``
    or a backend in ``backends`` (given by ``backend_option``; none for a command without
    one) cannot use (0, auto, is never refused: it splits only where it can)."""
    if n < 0:
        raise CommandError(f"--sample-devices must be 0 (auto) or more, got {n}")
    if n <= 1:
        return
    for b in backends:
        if b not in ("auto", "scan"):
            raise CommandError(f"--sample-devices splits the scan rollout; {backend_option} {b} runs on one device")
    for k in samples:
        if k % n:
            raise CommandError(f"--samples {k} does not split evenly over --sample-devices {n}")


def refuse_kernel_split(split: tuple | None, planner: str, resolved_backend: str, remedy: str) -> None:
    """Refuses (one line) to split samples (``split`` not ``None``) of a planner (named by
    ``planner``) whose rollout resolves to a Pallas kernel, which runs on one device: a
    backend that only resolves once JAX has started (``auto`` on a GPU), where
    :func:`check_sample_devices` could not see it."""
    import jax

    if split is not None and resolved_backend != "scan":
        raise CommandError(f"--sample-devices splits the scan rollout; {planner} resolves to {resolved_backend} "
                           f"on this {jax.default_backend()}: {remedy}")


def first_devices(n: int, option: str = "--sample-devices") -> tuple | None:
    """The first ``n`` devices of JAX's default platform (``None`` for one: the plan's own
    placement), or a CommandError when fewer are visible."""
    import jax

    if n == 1:
        return None
    visible = jax.devices()
    if len(visible) < n:
        raise CommandError(f"{option} {n}: only {len(visible)} {jax.default_backend()} device(s) visible")
    return tuple(visible[:n])


def join_job(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    """Joins a multi-process JAX job (``jax.distributed.initialize``) before JAX starts.

    What is not given comes from ``$JAX_COORDINATOR_ADDRESS`` or the cluster's scheduler
    (SLURM, Open MPI, Kubernetes, Cloud TPU); a job nothing describes is a CommandError
    saying which options to pass. CPU devices of different processes exchange arrays over
    Gloo (JAX's CPU client has no cross-process collectives without it); Gloo's lines go
    to stderr, the command's results alone to stdout.
    """
    import jax

    if coordinator is not None:
        host, _, port = coordinator.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise CommandError(f"--coordinator must be HOST:PORT (a port 1-65535), got {coordinator!r}")
    if num_processes is not None:
        check_at_least("--num-processes", (num_processes,))
    if process_id is not None and (process_id < 0 or (num_processes is not None and process_id >= num_processes)):
        bound = f" and below --num-processes {num_processes}" if num_processes is not None else ""
        raise CommandError(f"--process-id must be 0 or more{bound}, got {process_id}")
    if _jax_started():
        raise CommandError("--distributed must take effect before JAX starts; it started already")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(coordinator, num_processes, process_id)
    except ValueError as err:
        raise CommandError(f"--distributed: JAX could not tell the job ({str(err).rstrip('.')}). Pass "
                           f"--coordinator HOST:PORT, --num-processes N and --process-id I (0 on the host at "
                           f"HOST), or run under a scheduler JAX reads (SLURM, Open MPI, Kubernetes, "
                           f"Cloud TPU)") from None
    _native_stdout_to_stderr()


def _native_stdout_to_stderr() -> None:
    """From here on, what native code prints to stdout goes to stderr, while Python's
    ``sys.stdout`` keeps the command's stdout for its results: Gloo announces every new
    group of processes there (``[Gloo] Rank 0 is connected to ...``), in the middle of a
    table. Nothing changes where either stream is not a file (a captured one)."""
    try:
        fd, log_fd = sys.stdout.fileno(), sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):
        return
    sys.stdout.flush()
    results = os.dup(fd)
    os.dup2(log_fd, fd)
    sys.stdout = os.fdopen(results, "w", buffering=1 if sys.stdout.line_buffering else -1,
                           encoding=sys.stdout.encoding, errors=sys.stdout.errors)
