"""The planner compiled for one call per control step from Python, and placed on devices.

:func:`jit_plan` is :func:`dualguard.mppi.plan` as the executable a controller calls once
per control step (a closed loop that jits its own loop calls ``plan`` instead;
:class:`dualguard.controller.Controller` wraps it for a car, the state kept on the device);
:func:`sample_split` and :func:`replicate` split a plan's ``K`` samples over several
devices of one platform.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from dualguard.mppi import MPPIConfig, plan


# XLA options for a planner executable called once per control step from Python. On a
# GPU, XLA would run the whole plan as one CUDA graph; launching its dozen kernels one by
# one instead was as fast per call on one host (within 5 %) and 17-50 % faster on
# another (docs/benchmarks.md, "GPU, current build"). A CPU ignores them; a plan inside
# a jitted loop is compiled with that loop, not with these.
PER_CALL_COMPILER_OPTIONS = {"xla_gpu_enable_command_buffer": ""}


def jit_plan(config: MPPIConfig, control_to_host: bool = False, sample_devices=None):
    """:func:`dualguard.mppi.plan` for ``config``, compiled for one call per control step from Python.

    Args:
        control_to_host: return ``u`` in pinned host memory of JAX's default device
            (replicated over ``sample_devices`` when given), so a controller that sends it
            to a car reads it with NumPy without a separate device-to-host copy (on an
            H100 that copy cost 0.4-0.5 ms per call; docs/benchmarks.md, "Reading the
            control on the host"). The planner state and the info stay on the device.
        sample_devices: split the ``K`` samples evenly over these devices
            (:func:`sample_split`), every input and output replicated on them: on the
            2-core CPU started with one JAX device per core, DualGuard planned at
            K = 1000, H = 100 in 8.3 ms a call against 10.6-12.2 ms on one device
            (docs/benchmarks.md). ``None``: one device. Place the arguments on them once
            with :func:`replicate`. Scan backend only.

    Returns:
        ``step(state, x, guard, task, switches=None) -> (state, u, info)``, jitted with
        :data:`PER_CALL_COMPILER_OPTIONS`. The same ``config`` (and devices) gives the same
        function back, so its compilations are reused. Inside a jitted closed loop, call
        :func:`dualguard.mppi.plan`.
    """
    if sample_devices is not None:
        sample_devices = tuple(sample_devices)
        check_sample_split(config, sample_devices)
        return _jitted_plan(config, control_to_host, sample_devices)
    return _jitted_plan(config, default_device() if control_to_host else None, None)


def check_sample_split(config: MPPIConfig, sample_devices: tuple) -> None:
    """Raises ValueError unless ``config``'s samples split over ``sample_devices``: distinct
    devices of one platform that divide ``K``, and the scan backend."""
    sample_split(sample_devices, config.samples)
    if config.resolved_backend() != "scan":
        raise ValueError(f"sample_devices splits the scan rollout; backend {config.backend!r} resolves "
                         f"to {config.resolved_backend()!r} (a Pallas kernel runs on one device)")


@functools.lru_cache(maxsize=32)  # bounded: each entry keeps its compiled executables alive
def _jitted_plan(config: MPPIConfig, host, sample_devices):
    if sample_devices is None:
        options = {} if host is None else control_to_host_options(host)
        return jax.jit(functools.partial(plan, config), compiler_options=PER_CALL_COMPILER_OPTIONS, **options)
    split = sample_split(sample_devices, config.samples)
    return jax.jit(functools.partial(plan, config, sample_sharding=split),
                   compiler_options=PER_CALL_COMPILER_OPTIONS, **replicated_options(split.mesh, host))


def sample_split(devices, samples: int | None = None) -> jax.sharding.NamedSharding:
    """The sharding that splits a plan's ``K`` samples over ``devices`` (one mesh axis,
    ``"samples"``), for :func:`dualguard.mppi.plan`'s ``sample_sharding``.

    Args:
        devices: distinct devices of one platform.
        samples: ``K``, checked to split evenly when given.
    """
    devices = tuple(devices)
    if not devices:
        raise ValueError("sample_devices is empty")
    if len(set(devices)) != len(devices):
        raise ValueError(f"sample_devices repeats a device: {list(devices)}")
    if len({d.platform for d in devices}) > 1:
        raise ValueError(f"sample_devices mixes platforms: {list(devices)}")
    if samples is not None and samples % len(devices):
        raise ValueError(f"{samples} samples do not split evenly over {len(devices)} devices")
    mesh = jax.sharding.Mesh(np.asarray(devices, dtype=object), ("samples",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("samples"))


def replicate(tree, sample_devices):
    """``tree`` (the plan's state, ``x``, guard and task) placed once on every one of
    ``sample_devices``, as a :func:`jit_plan` split over them takes its arguments (an
    argument on one device would be copied to the others at every call); ``tree`` itself
    for ``None`` (one device, as :func:`jit_plan` takes it)."""
    if sample_devices is None:
        return tree
    mesh = sample_split(sample_devices).mesh
    return jax.device_put(tree, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))


def replicated_options(mesh: jax.sharding.Mesh, control_to_host: bool = False) -> dict:
    """``jax.jit`` options for a plan ``(state, u, info)`` split over ``mesh``: every argument
    and output replicated on it (the state a call returns chains into the next call), ``u``
    in pinned host memory with ``control_to_host``."""
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    u = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(), memory_kind="pinned_host")
    return {"in_shardings": replicated, "out_shardings": (replicated, u if control_to_host else replicated, replicated)}


def default_device() -> jax.Device:
    """JAX's default device: ``jax_default_device`` if set, else the first local one."""
    device = jax.config.jax_default_device
    if isinstance(device, str):
        device = jax.devices(device)[0]
    return device or jax.local_devices()[0]


def control_to_host_options(device: jax.Device | None = None) -> dict:
    """``jax.jit`` options for a plan ``(state, u, info)`` that returns ``u`` in pinned host
    memory of ``device`` (by default :func:`default_device`).

    The state and info come back committed to that device, so every argument is placed
    there too: the state a call returns then chains into the next call with the same
    signature as :func:`dualguard.mppi.init`'s, instead of compiling the plan a second time.
    """
    device = device or default_device()
    on_device = jax.sharding.SingleDeviceSharding(device)
    pinned = jax.sharding.SingleDeviceSharding(device, memory_kind="pinned_host")
    return {"in_shardings": on_device, "out_shardings": (on_device, pinned, on_device)}
