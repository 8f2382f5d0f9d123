"""Regular grids and multilinear interpolation in JAX.

A :class:`GridSpec` holds the static axes (lower corner, spacing, shape, which
dimensions are periodic). A :class:`GridField` stores ``C`` channels per node in one
flat, node-interleaved table so a lookup gathers each corner's channels from adjacent
memory; the same lookup code runs under ``vmap`` and inside the fused GPU kernel,
where the table is a kernel reference. A :class:`ValueGrid` is a field whose channels
are ``V`` and its node gradient (central differences), so value and gradient come from
one trilinear lookup.

A query outside a non-periodic axis returns the field's ``outside`` values: for a
value function that is a negative number (unsafe) and a zero gradient, never NaN.
NaN coordinates count as outside.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from dualguard.dynamics import is_integer


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """Static description of a regular grid.

    Node ``i`` of axis ``a`` sits at ``lo[a] + i * spacing[a]``. A periodic axis has
    period ``shape[a] * spacing[a]`` (its last node is one spacing short of the period).
    """

    lo: tuple[float, ...]
    spacing: tuple[float, ...]
    shape: tuple[int, ...]
    periodic: tuple[bool, ...]

    def __post_init__(self):
        n = len(self.shape)
        if not (len(self.lo) == len(self.spacing) == len(self.periodic) == n) or n == 0:
            raise ValueError(
                f"GridSpec axes disagree: lo {len(self.lo)}, spacing {len(self.spacing)}, "
                f"shape {len(self.shape)}, periodic {len(self.periodic)}"
            )
        if not all(is_integer(v) for v in self.shape):
            raise ValueError(f"GridSpec.shape must be integers, got {self.shape!r}")
        if not all(isinstance(p, (bool, np.bool_)) for p in self.periodic):
            raise ValueError(f"GridSpec.periodic must be booleans, got {self.periodic!r}")
        # Stored as plain tuples of Python numbers: the spec is static (hashed by jit).
        object.__setattr__(self, "lo", tuple(float(v) for v in self.lo))
        object.__setattr__(self, "spacing", tuple(float(v) for v in self.spacing))
        object.__setattr__(self, "shape", tuple(int(v) for v in self.shape))
        object.__setattr__(self, "periodic", tuple(bool(p) for p in self.periodic))
        for a in range(n):
            if not math.isfinite(self.lo[a]):
                raise ValueError(f"GridSpec.lo[{a}] must be finite, got {self.lo[a]!r}")
            if not (math.isfinite(self.spacing[a]) and self.spacing[a] > 0):
                raise ValueError(f"GridSpec.spacing[{a}] must be positive, got {self.spacing[a]!r}")
            if int(self.shape[a]) < 2:
                raise ValueError(f"GridSpec.shape[{a}] must be >= 2, got {self.shape[a]!r}")

    @classmethod
    def from_bounds(cls, lo: Sequence[float], hi: Sequence[float], shape: Sequence[int],
                    periodic: Sequence[bool] | None = None) -> "GridSpec":
        """Nodes span ``[lo, hi]`` inclusive on ordinary axes and ``[lo, hi)`` on periodic ones."""
        periodic = tuple(bool(p) for p in (periodic or [False] * len(shape)))
        spacing = tuple(
            (h - l) / (n if p else n - 1) for l, h, n, p in zip(lo, hi, shape, periodic)
        )
        return cls(tuple(float(v) for v in lo), tuple(float(s) for s in spacing),
                   tuple(int(n) for n in shape), periodic)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def hi(self) -> tuple[float, ...]:
        """Upper end of each axis: the last node, or the period end on periodic axes."""
        return tuple(
            l + s * (n if p else n - 1) for l, s, n, p in zip(self.lo, self.spacing, self.shape, self.periodic)
        )

    def coordinates(self, axis: int) -> np.ndarray:
        """Node coordinates ``(shape[axis],)`` float64."""
        return self.lo[axis] + self.spacing[axis] * np.arange(self.shape[axis], dtype=np.float64)

    def nodes(self) -> np.ndarray:
        """All node coordinates ``(*shape, ndim)`` float64."""
        return np.stack(np.meshgrid(*[self.coordinates(a) for a in range(self.ndim)], indexing="ij"), -1)

    def to_dict(self) -> dict:
        return {"lo": list(self.lo), "spacing": list(self.spacing), "shape": list(self.shape),
                "periodic": list(self.periodic)}

    @classmethod
    def from_dict(cls, d: dict) -> "GridSpec":
        return cls(tuple(float(v) for v in d["lo"]), tuple(float(v) for v in d["spacing"]),
                   tuple(int(v) for v in d["shape"]), tuple(bool(v) for v in d["periodic"]))


# How far (in cells) past an end node of an ordinary axis a query still counts as inside:
# float32 rounding of ``(x - lo) / spacing`` puts up to a few 1e-6 cells of error on a query
# exactly on the last node, and 1e-4 of a 5 cm cell is 5 micrometres.
EDGE_TOLERANCE = 1e-4


def _static(**kw):
    return dataclasses.field(metadata=dict(static=True), **kw)


def _corners(ndim: int) -> list[tuple[int, ...]]:
    """Cell corners in C order: ``(0, ..., 0), (0, ..., 1), ...``."""
    return list(itertools.product((0, 1), repeat=ndim))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Cell:
    """Where query points fall in a grid.

    Attributes:
        index: per axis, the lower-corner node index (int32 arrays of the query shape).
        frac: per axis, the position inside the cell in ``[0, 1]``.
        inside: the query is inside every non-periodic axis (and finite).
    """

    index: tuple
    frac: tuple
    inside: jax.Array

    def weights(self) -> list:
        """Multilinear weights of the ``2^d`` corners, in :func:`_corners` order."""
        out = []
        for corner in _corners(len(self.frac)):
            w = 1.0
            for f, bit in zip(self.frac, corner):
                w = w * (f if bit else 1.0 - f)
            out.append(w)
        return out


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GridField:
    """``C`` channels on a :class:`GridSpec`, multilinearly interpolated.

    The table repeats the first node of each periodic axis after its last one, so the
    two nodes of a cell are always adjacent in memory: on a CPU a lookup is one gather
    of a ``2 x ... x 2 x C`` block per query, in a kernel it is one load per corner and
    channel with no wrap-around arithmetic (of a corner's row of channels, for several).

    Attributes:
        table: ``(prod(padded_shape) * C,)`` float32, C-order over the padded grid shape,
            channels last.
        spec: the static axes.
        channels: ``C``.
        outside: per-channel values returned for queries outside a non-periodic axis.
    """

    table: jax.Array
    spec: GridSpec = _static()
    channels: int = _static(default=1)
    outside: tuple[float, ...] = _static(default=(0.0,))

    @property
    def padded_shape(self) -> tuple[int, ...]:
        return tuple(n + 1 if p else n for n, p in zip(self.spec.shape, self.spec.periodic))

    @classmethod
    def from_channels(cls, spec: GridSpec, values: np.ndarray, outside: Sequence[float]) -> "GridField":
        """Builds a field from ``values (*spec.shape, C)`` (float), validating shape and
        finiteness as stored: in float32, so 1e39 (inf there) is refused too."""
        values = np.asarray(values)
        if values.ndim != spec.ndim + 1 or tuple(values.shape[:-1]) != spec.shape:
            raise ValueError(f"field values have shape {values.shape}, expected {spec.shape} + (channels,)")
        with np.errstate(over="ignore", invalid="ignore"):
            stored = values.astype(np.float32)
        if not np.all(np.isfinite(stored)):
            bad = np.argwhere(~np.isfinite(stored))[0]
            raise ValueError(f"field values contain NaN/inf (or exceed float32's range, "
                             f"{np.finfo(np.float32).max:.3g}), first at index {tuple(int(i) for i in bad)}")
        channels = values.shape[-1]
        outside = tuple(float(v) for v in outside)
        if len(outside) != channels:
            raise ValueError(f"outside needs {channels} values, got {len(outside)}")
        with np.errstate(over="ignore"):
            if not np.all(np.isfinite(np.asarray(outside, np.float32))):
                raise ValueError(f"outside values must be finite in float32, got {outside}")
        pad = [(0, 1) if p else (0, 0) for p in spec.periodic] + [(0, 0)]
        table = jnp.asarray(np.pad(stored, pad, mode="wrap").reshape(-1))
        return cls(table, spec, channels, outside)

    def lookup_parts(self, x: Sequence, channels: Sequence[int] | None = None) -> tuple:
        """Interpolates channels at ``x`` given as ``ndim`` arrays of one shape.

        Works with ``self.table`` a JAX array or a Pallas reference (any object that
        supports ``table[int_array]``): on a reference each corner is one load per channel,
        or one row load of several contiguous channels (:meth:`_corner_rows`); on an array
        one gather per query fetches the whole cell.

        Args:
            x: ``ndim`` coordinate arrays (or scalars) of one shape.
            channels: which channels to read (default all).

        Returns:
            one array of the query shape per requested channel.
        """
        wanted = tuple(range(self.channels)) if channels is None else tuple(channels)
        cell = self.locate(x)
        if isinstance(jax.typeof(self.table), jax.core.ShapedArray):
            return self.combine(cell, self.gather(cell), wanted)
        c = self.channels
        strides = [int(v) * c for v in np.cumprod((1,) + self.padded_shape[::-1])[::-1][1:]]
        base = sum(i * st for i, st in zip(cell.index, strides))
        offsets = [sum(bit * st for bit, st in zip(corner, strides)) for corner in _corners(self.spec.ndim)]
        n = len(wanted)
        if n > 1 and not n & (n - 1) and wanted == tuple(range(wanted[0], wanted[0] + n)):
            acc = self._corner_rows(base, offsets, cell.weights(), wanted)
        else:
            acc = [0.0] * len(wanted)
            for offset, w in zip(offsets, cell.weights()):
                acc = [a + w * self.table[base + (offset + ch)] for a, ch in zip(acc, wanted)]
        return tuple(jnp.where(cell.inside, acc[j], self.outside[ch]) for j, ch in enumerate(wanted))

    def _corner_rows(self, base, offsets, weights, wanted) -> list:
        """Kernel lookup of ``wanted``, a power-of-two run of contiguous channels: one
        ``(..., len(wanted))`` row load per corner.

        A row's channels lie side by side in the table, so Triton reads it as one vector
        load and spreads a sample's row over the threads that share the sample (two per
        sample in a program of 16): they share its loads and interpolation instead of each
        issuing ``2^d * C`` loads of its own. Each channel is then summed out of its
        column. The sum over corners runs in the same order as the scalar path's. A clamp
        for other widths would hide the contiguity from Triton, so they take the scalar
        path.

        Returns:
            one array of the query shape per wanted channel (inside values only).
        """
        column = jax.lax.broadcasted_iota(jnp.int32, (len(wanted),), 0)
        first = jnp.asarray(base)[..., None] + (wanted[0] + column)
        acc = None
        for offset, w in zip(offsets, weights):
            term = jnp.asarray(w)[..., None] * self.table[first + offset]
            acc = term if acc is None else acc + term
        return [jnp.sum(jnp.where(column == j, acc, 0.0), axis=-1) for j in range(len(wanted))]

    def locate(self, x: Sequence) -> "Cell":
        """The cell holding each query point: lower-corner indices, fractions, inside flag."""
        spec = self.spec
        lo_idx, frac, inside = [], [], None
        for a in range(spec.ndim):
            pos = (x[a] - spec.lo[a]) * (1.0 / spec.spacing[a])
            n = spec.shape[a]
            if spec.periodic[a]:
                # NaN/inf would wrap to an arbitrary node: count them as outside instead.
                ok = jnp.abs(pos) < 1e30
                pos = jnp.where(ok, pos, 0.0)
                pos = pos - n * jnp.floor(pos * (1.0 / n))
                i0 = jnp.clip(jnp.floor(pos), 0, n - 1)
            else:
                # A query on an end node can round a hair past it in float32: still inside.
                ok = (pos >= -EDGE_TOLERANCE) & (pos <= n - 1.0 + EDGE_TOLERANCE)
                i0 = jnp.clip(jnp.floor(pos), 0, n - 2)
            inside = ok if inside is None else inside & ok
            frac.append(jnp.clip(pos - i0, 0.0, 1.0))
            lo_idx.append(i0.astype(jnp.int32))
        return Cell(tuple(lo_idx), tuple(frac), inside)

    def gather(self, cell: "Cell") -> jax.Array:
        """The cell's ``2^d`` corner rows of all channels, ``(..., 2^d, C)`` (array tables).

        One gather op per query batch: XLA on the CPU pays per gather op and per fused
        consumer, not per byte, so whole cells beat one gather per corner and channel.
        A single query (the executed control's filter, Shield's repair) is a dynamic
        slice instead, whose index arithmetic XLA fuses into the interpolation (the same
        values; on a GPU Shield-MPPI's plan took 12-16 % less time per call,
        docs/benchmarks.md).
        """
        ndim, c = self.spec.ndim, self.channels
        table = self.table.reshape(self.padded_shape + (c,))
        corner = jnp.broadcast_arrays(*cell.index)
        if corner[0].ndim == 0:
            block = jax.lax.dynamic_slice(table, (*corner, jnp.zeros((), jnp.int32)), (2,) * ndim + (c,))
            return block.reshape((2 ** ndim, c))
        idx = jnp.stack(corner, -1)
        batch = idx.shape[:-1]
        flat_idx = idx.reshape(-1, ndim)
        zero = jnp.zeros((flat_idx.shape[0], 1), jnp.int32)
        blocks = jax.lax.gather(
            table,
            jnp.concatenate([flat_idx, zero], -1),
            jax.lax.GatherDimensionNumbers(offset_dims=tuple(range(1, ndim + 2)), collapsed_slice_dims=(),
                                           start_index_map=tuple(range(ndim + 1))),
            slice_sizes=(2,) * ndim + (c,),
            mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS,
        )
        return blocks.reshape(batch + (2 ** ndim, c))

    def combine(self, cell: "Cell", blocks: jax.Array, channels: Sequence[int] | None = None) -> tuple:
        """Interpolates from gathered ``blocks (..., 2^d, C)``; same result as :meth:`lookup_parts`."""
        wanted = tuple(range(self.channels)) if channels is None else tuple(channels)
        acc = [0.0] * len(wanted)
        for j, w in enumerate(cell.weights()):
            acc = [a + w * blocks[..., j, ch] for a, ch in zip(acc, wanted)]
        return tuple(jnp.where(cell.inside, acc[k], self.outside[ch]) for k, ch in enumerate(wanted))

    def lookup(self, x) -> jax.Array:
        """Interpolates at ``x (..., ndim)``; returns ``(..., C)``."""
        x = _query_points(x, self.spec.ndim)
        return jnp.stack(self.lookup_parts([x[..., a] for a in range(self.spec.ndim)]), -1)

    def node_values(self) -> np.ndarray:
        """The node values ``(*spec.shape, C)`` as numpy (without the periodic padding)."""
        full = np.asarray(self.table).reshape(self.padded_shape + (self.channels,))
        return full[tuple(slice(0, n) for n in self.spec.shape)]


def _query_points(x, ndim: int) -> jax.Array:
    """``x (..., ndim)`` as float32, or a ValueError naming the mismatch."""
    x = jnp.asarray(x, jnp.float32)
    if x.ndim == 0 or x.shape[-1] != ndim:
        raise ValueError(f"query points have last axis {x.shape[-1] if x.ndim else None}, grid has {ndim} dims")
    return x


def node_gradient(spec: GridSpec, values: np.ndarray) -> np.ndarray:
    """Central-difference gradient at the nodes, ``(*shape) -> (*shape, ndim)`` float64.

    Periodic axes wrap; ordinary axes use one-sided differences at their ends.
    """
    values = np.asarray(values, np.float64)
    grads = []
    for a in range(spec.ndim):
        h = spec.spacing[a]
        if spec.periodic[a]:
            g = (np.roll(values, -1, axis=a) - np.roll(values, 1, axis=a)) / (2 * h)
        else:
            g = np.gradient(values, h, axis=a, edge_order=1)
        grads.append(g)
    return np.stack(grads, -1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ValueGrid:
    """A value function ``V`` on a grid with its node gradient, for the safety filter.

    The gradient is the trilinear interpolation of central differences at the nodes, not
    the interpolant's own piecewise-constant gradient: ``u*_safe`` read from the latter
    lets adversarial filtered runs slide below ``V = 0`` at the threshold of
    :func:`dualguard.filters.recommended_threshold` (docs/benchmarks.md, "Grid layouts
    tried and not shipped"). ``V > 0`` is safe. Queries outside the grid return
    ``outside_value < 0`` (unsafe) with a zero gradient.
    """

    field: GridField

    @classmethod
    def from_values(cls, spec: GridSpec, values: np.ndarray, outside_value: float | None = None) -> "ValueGrid":
        """Builds from node values ``(*spec.shape)``; ``outside_value`` defaults to ``min(V, 0) - 1``."""
        values = np.asarray(values, np.float64)
        if values.shape != spec.shape:
            raise ValueError(f"value array has shape {values.shape}, grid spec expects {spec.shape}")
        if not np.all(np.isfinite(values)):
            bad = np.argwhere(~np.isfinite(values))[0]
            raise ValueError(f"value array contains NaN/inf, first at index {tuple(int(i) for i in bad)}")
        if outside_value is None:
            outside_value = min(float(values.min()), 0.0) - 1.0
        if not (math.isfinite(outside_value) and outside_value < 0):
            raise ValueError(f"outside_value must be finite and negative (unsafe), got {outside_value!r}")
        stacked = np.concatenate([values[..., None], node_gradient(spec, values)], -1)
        return cls(GridField.from_channels(spec, stacked, (outside_value,) + (0.0,) * spec.ndim))

    @property
    def spec(self) -> GridSpec:
        return self.field.spec

    def values(self) -> np.ndarray:
        """Node values ``(*shape)`` as numpy."""
        return self.field.node_values()[..., 0]

    def value_and_grad_parts(self, x: Sequence) -> tuple:
        """``(V, (dV/dx_0, ...))`` at ``x`` given as parts."""
        out = self.field.lookup_parts(x)
        return out[0], tuple(out[1:])

    def value_parts(self, x: Sequence):
        """``V`` at ``x`` given as parts (reads only the value channel)."""
        return self.field.lookup_parts(x, channels=(0,))[0]

    def value(self, x) -> jax.Array:
        """``V`` at ``x (..., ndim)``; shape ``(...)``."""
        x = _query_points(x, self.spec.ndim)
        return self.value_parts([x[..., a] for a in range(self.spec.ndim)])

    def value_and_grad(self, x) -> tuple[jax.Array, jax.Array]:
        """``V (...)`` and ``grad V (..., ndim)`` at ``x (..., ndim)``."""
        out = self.field.lookup(x)
        return out[..., 0], out[..., 1:]
