"""The scan rollout's value-grid reads as compiled kernels on the CPU (one XLA FFI call a step).

On the CPU, XLA's gather costs per element it gathers: reading ``V`` and its gradient
for every sample at every rollout step made DualGuard 1.5-1.6x obs_penalty's time,
where reading ``V`` alone (the BRT and Shield costs) already cost 1.38x
(docs/benchmarks.md, "CPU"). ``native_filter.cc`` holds two kernels, each one loop over
the samples: the sample filter (the lookup of ``V`` and its gradient, ``u*_safe`` and
the least-restrictive select; four 8-float loads a sample with AVX2) and the lookup of
``V`` alone.

The first use in a process compiles it with the system's C++ compiler (``$CXX``, else
``c++`` or ``g++``) into :func:`library_dir`, under a name that fingerprints the source,
the compiler, its flags and jaxlib, and registers it with XLA; later processes load that
file. Where it cannot be built,
``MPPIConfig(lookup_kernel="auto")`` keeps XLA's lookup (with one warning) and
``lookup_kernel="native"`` raises :class:`NativeBuildError`.

Both read a 3-D ``(x, y, theta)`` value grid, periodic in theta (the racing BRT), of
fewer than 2^31 table floats (:func:`supports_grid`); the sample filter serves the
kinematic bicycle (:func:`supports`).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import pathlib
import shutil
import subprocess
import tempfile
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from dualguard.grid import EDGE_TOLERANCE

SOURCE = pathlib.Path(__file__).with_name("native_filter.cc")
FILTER_TARGET = "dualguard_sample_filter"
VALUE_TARGET = "dualguard_value_lookup"
LOOKUP_KERNELS = ("auto", "xla", "native")


class NativeBuildError(RuntimeError):
    """The CPU kernels could not be compiled or loaded."""


def compiler() -> str | None:
    """The C++ compiler used: ``$CXX``, else ``c++`` or ``g++`` on the PATH, else None."""
    return os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")


def _vector_flags() -> list[str]:
    """``-mavx2 -mfma`` where this machine's CPU has both (Linux), else none (a scalar loop)."""
    try:
        text = pathlib.Path("/proc/cpuinfo").read_text()
    except OSError:
        return []
    for line in text.splitlines():
        if line.startswith("flags"):
            return ["-mavx2", "-mfma"] if {"avx2", "fma"} <= set(line.split(":", 1)[1].split()) else []
    return []


def library_dir() -> pathlib.Path:
    """Where compiled kernels are kept: ``$DUALGUARD_NATIVE_DIR``, else
    ``$XDG_CACHE_HOME/dualguard/native`` (``~/.cache/dualguard/native``).

    Not the BRT cache (``$DUALGUARD_CACHE``): users and tests point that at fresh
    folders freely, and each would compile the kernel again.
    """
    if os.environ.get("DUALGUARD_NATIVE_DIR"):
        return pathlib.Path(os.environ["DUALGUARD_NATIVE_DIR"])
    try:
        root = os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache"
    except RuntimeError:  # no home folder to be found
        root = pathlib.Path(tempfile.gettempdir())
    return pathlib.Path(root) / "dualguard" / "native"


def build(cxx: str | None = None, directory: pathlib.Path | None = None) -> pathlib.Path:
    """The compiled kernel's path, compiling it first if no library of this recipe exists.

    The library is written to a temporary file and renamed, so a process never loads a
    half-written one and concurrent builds each write a whole file.

    Args:
        cxx: the compiler (default :func:`compiler`).
        directory: where libraries are kept (default :func:`library_dir`).

    Raises:
        NativeBuildError: no compiler, or it failed (its last lines are in the message).
    """
    import jaxlib

    cxx = cxx or compiler()
    if not cxx:
        raise NativeBuildError("no C++ compiler found: set CXX or install g++")
    flags = ["-O3", "-std=c++17", "-shared", "-fPIC", "-ffp-contract=off", "-fno-trapping-math", "-fno-math-errno",
             "-w", *_vector_flags()]
    recipe = "\0".join([SOURCE.read_text(), cxx, *flags, jaxlib.__version__])
    directory = pathlib.Path(directory) if directory is not None else library_dir()
    target = directory / f"sample_filter-{hashlib.sha256(recipe.encode()).hexdigest()[:16]}.so"
    if target.is_file():
        return target
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, partial = tempfile.mkstemp(prefix=".sample_filter-", suffix=".so", dir=directory)
        os.close(fd)
    except OSError as err:
        raise NativeBuildError(f"{directory}: cannot write the compiled kernels there ({err.strerror})") from None
    try:
        try:
            run = subprocess.run([cxx, *flags, "-I", jax.ffi.include_dir(), str(SOURCE), "-o", partial],
                                 capture_output=True, text=True, timeout=300)
        except (OSError, subprocess.TimeoutExpired) as err:
            raise NativeBuildError(f"{cxx} could not run: {err}") from None
        if run.returncode:
            tail = " | ".join((run.stderr or run.stdout).strip().splitlines()[-3:])
            raise NativeBuildError(f"{cxx} failed on {SOURCE.name} (exit {run.returncode}): {tail}")
        os.replace(partial, target)
    finally:
        if os.path.exists(partial):
            os.unlink(partial)
    return target


_LIBRARIES: list[ctypes.CDLL] = []  # loaded libraries stay referenced for the process


@functools.cache
def load() -> pathlib.Path:
    """Builds (once per process) and registers the kernel with XLA; its library's path.

    Raises:
        NativeBuildError: as :func:`build`, or the library does not load.
    """
    path = build()
    try:
        library = ctypes.cdll.LoadLibrary(str(path))
        handlers = {FILTER_TARGET: library.DualguardSampleFilter, VALUE_TARGET: library.DualguardValueLookup}
    except (OSError, AttributeError) as err:
        raise NativeBuildError(f"{path}: cannot load the compiled kernels ({err})") from None
    if not _LIBRARIES:  # the targets are registered once; a rebuilt library serves the same code
        for target, handler in handlers.items():
            jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(handler), platform="cpu")
    _LIBRARIES.append(library)
    return path


@functools.cache
def available() -> bool:
    """Whether the kernel is loaded or can be (warns once, with the reason, when not)."""
    try:
        load()
    except NativeBuildError as err:
        warnings.warn(f"dualguard: the CPU rollout reads the value grid with XLA's lookup instead of the "
                      f"compiled kernels: {err}", RuntimeWarning, stacklevel=2)
        return False
    return True


MAX_TABLE_FLOATS = 2**31 - 1
"""The largest value table the kernels read: they offset into it with 32-bit integers."""


def table_floats(spec) -> int:
    """The floats of the kernels' table of a ``(x, y, theta)`` grid: four channels a node,
    the first heading repeated after the last."""
    n0, n1, n2 = spec.shape
    return n0 * n1 * (n2 + 1) * 4


def grid_problem(guard) -> str | None:
    """Why the kernels cannot read this guard, completing ``lookup_kernel='native' ...``;
    None where they can: a ``(x, y, theta)`` value grid, periodic in theta only, with the
    value's gradient, whose table has at most :data:`MAX_TABLE_FLOATS` floats."""
    spec = guard.spec
    if not (spec.ndim == 3 and tuple(spec.periodic) == (False, False, True) and guard.field.channels == 4):
        return "needs a 3-D (x, y, theta) value grid periodic in theta only"
    floats = table_floats(spec)
    if floats > MAX_TABLE_FLOATS:
        return (f"reads value tables of at most {MAX_TABLE_FLOATS} floats (32-bit offsets); this grid of "
                f"{spec.shape} nodes needs {floats}: use lookup_kernel='xla' or a coarser grid")
    return None


def supports_grid(guard) -> bool:
    """Whether the kernels read this guard (:func:`grid_problem` finds nothing)."""
    return grid_problem(guard) is None


def supports(model, guard) -> bool:
    """Whether the sample filter's kernel computes this filter: the kinematic bicycle's
    ``u*_safe`` on a grid of :func:`supports_grid`."""
    from dualguard.dynamics import KinematicBicycle

    return isinstance(model, KinematicBicycle) and supports_grid(guard)


def _grid_attributes(guard) -> tuple:
    """The FFI attributes that locate a query in ``guard``'s table."""
    spec, f32 = guard.spec, np.float32
    return (("lo0", f32(spec.lo[0])), ("lo1", f32(spec.lo[1])), ("lo2", f32(spec.lo[2])),
            ("inv0", f32(1.0 / spec.spacing[0])), ("inv1", f32(1.0 / spec.spacing[1])),
            ("inv2", f32(1.0 / spec.spacing[2])),
            ("n0", np.int64(spec.shape[0])), ("n1", np.int64(spec.shape[1])), ("n2", np.int64(spec.shape[2])),
            ("edge_tolerance", f32(EDGE_TOLERANCE)), ("outside", f32(guard.field.outside[0])))


def _call(target: str, attributes: tuple, guard, parts) -> tuple:
    """The kernel ``target`` on ``parts`` broadcast to one shape."""
    load()
    parts = [jnp.asarray(a, jnp.float32) for a in parts]
    shape = jnp.broadcast_shapes(*(p.shape for p in parts))
    return _kernel(target, attributes)(guard.field.table, *(jnp.broadcast_to(p, shape) for p in parts))


def value_lookup(guard, x) -> jax.Array:
    """``V`` at ``x``, on the CPU kernel: :meth:`dualguard.grid.ValueGrid.value_parts`
    to the rounding of its sums.

    Args:
        guard: a :class:`~dualguard.grid.ValueGrid` of :func:`supports_grid`.
        x: ``(x, y, theta)`` arrays of one shape ``(...)`` (or scalars).

    Returns:
        ``V (...)``; the outside value off the grid and at a non-finite state.

    Raises:
        NativeBuildError: the kernel cannot be built (:func:`load`).
    """
    (value,) = _call(VALUE_TARGET, _grid_attributes(guard), guard, x)
    return value


def sample_filter(model, guard, threshold: float, x, u) -> tuple[tuple, jax.Array]:
    """The least-restrictive filter of sampled controls, on the CPU kernel.

    Args:
        model: a :class:`~dualguard.dynamics.KinematicBicycle` (see :func:`supports`).
        guard: its :class:`~dualguard.grid.ValueGrid`.
        threshold: filter where ``V <= threshold``.
        x: ``(x, y, theta)`` arrays of one shape ``(...)`` (or scalars).
        u: ``(speed, steering)`` arrays of that shape, already inside the control bounds.

    Returns:
        ``((speed, steering), filtered)``: ``u*_safe`` where filtered, ``u`` elsewhere,
        the same as :func:`dualguard.mppi.sampled_control` on XLA's lookup.

    Raises:
        NativeBuildError: the kernel cannot be built (:func:`load`).
    """
    speed, steer, filtered = _call(FILTER_TARGET, _filter_attributes(model, guard, threshold), guard, (*x, *u))
    return (speed, steer), filtered


def _filter_attributes(model, guard, threshold: float) -> tuple:
    """The sample filter's FFI attributes: the grid's, the threshold and the model's bounds."""
    (steer_lo, steer_hi), (v_lo, v_hi), f32 = model.steer_range, model.speed_range, np.float32
    tan_lo, tan_hi = model.steer_tangents()
    return _grid_attributes(guard) + (
        ("threshold", f32(threshold)), ("v_lo", f32(v_lo)), ("v_hi", f32(v_hi)), ("steer_lo", f32(steer_lo)),
        ("steer_hi", f32(steer_hi)), ("tan_lo", f32(tan_lo)), ("tan_hi", f32(tan_hi)),
        ("wheelbase", f32(model.wheelbase)))


@functools.lru_cache(maxsize=64)
def _kernel(target: str, attributes: tuple):
    """The FFI call of ``target`` for one grid (and model), batched by hand: a vmapped
    call runs the kernel once on all lanes' samples (flattened), the table not copied
    per lane. Its outputs: the sample filter's speed, steering and flag, or ``V``."""
    filtering = target == FILTER_TARGET

    @jax.custom_batching.custom_vmap
    def call(table, *parts):
        out = jax.ShapeDtypeStruct(parts[0].shape, jnp.float32)
        shapes = (out, out, jax.ShapeDtypeStruct(parts[0].shape, jnp.bool_)) if filtering else (out,)
        return tuple(jax.ffi.ffi_call(target, shapes)(table, *parts, **dict(attributes)))

    @call.def_vmap
    def batched(axis_size, in_batched, table, *parts):
        parts = [p if b else jnp.broadcast_to(p, (axis_size, *p.shape)) for p, b in zip(parts, in_batched[1:])]
        if in_batched[0]:  # a table per lane
            outs = jax.lax.map(lambda args: call(*args), (table, *parts))
        else:
            outs = tuple(o.reshape(parts[0].shape) for o in call(table, *(p.reshape(-1) for p in parts)))
        return outs, tuple(True for _ in outs)

    return call
