"""Regular grids and multilinear interpolation in JAX.

A :class:`GridSpec` holds the static axes (lower corner, spacing, shape, which
dimensions are periodic). A :class:`GridField` stores ``C`` channels in one flat,
cell-major table (each cell's corners in one contiguous row), so a lookup reads one row
per query; the same lookup code runs under ``vmap`` and inside the fused GPU kernel,
where the table is a kernel reference. A :class:`ValueGrid` is a field whose channels
are ``V`` and its node gradient (central differences), so value and gradient come from
one trilinear lookup of one row.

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


def _static(**kw):
    return dataclasses.field(metadata=dict(static=True), **kw)


def _corners(ndim: int) -> list[tuple[int, ...]]:
    """Cell corners in C order: ``(0, ..., 0), (0, ..., 1), ...`` (the last axis fastest)."""
    return list(itertools.product((0, 1), repeat=ndim))


def multilinear(corners: Sequence, frac: Sequence):
    """Multilinear interpolation of ``2^d`` corner values (C order) at cell fractions ``frac (d,)``.

    Nested lerps along the last axis first: ``2^d - 1`` lerps, elementwise on arrays.
    """
    vals = list(corners)
    for f in reversed(tuple(frac)):
        vals = [lo + f * (hi - lo) for lo, hi in zip(vals[0::2], vals[1::2])]
    return vals[0]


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


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GridField:
    """``C`` channels on a :class:`GridSpec`, multilinearly interpolated.

    The table is cell-major: row ``r`` (C order over :attr:`cell_shape`) holds, channel
    after channel, the values at the ``2^d`` corners of cell ``r`` (C order). A lookup
    then reads one contiguous span of one row per query: on a CPU one gather of the
    requested channels' ``2^d`` values each (XLA pays per gathered element, and
    contiguous rows miss the cache far less than the ``2^d`` strided nodes), in a kernel
    ``2^d`` loads per channel from one or two cache lines. A periodic axis has as many
    cells as nodes (the last cell wraps to node 0), so a lookup needs no wrap-around
    arithmetic. The price is ``2^d`` copies of every node.

    Attributes:
        table: ``(prod(cell_shape) * C * 2^d,)`` float32.
        spec: the static axes.
        channels: ``C``.
        outside: per-channel values returned for queries outside a non-periodic axis.
    """

    table: jax.Array
    spec: GridSpec = _static()
    channels: int = _static(default=1)
    outside: tuple[float, ...] = _static(default=(0.0,))

    @property
    def cell_shape(self) -> tuple[int, ...]:
        """Cells per axis: ``n - 1`` on ordinary axes, ``n`` on periodic ones."""
        return tuple(n if p else n - 1 for n, p in zip(self.spec.shape, self.spec.periodic))

    @property
    def row_width(self) -> int:
        """Floats per cell row: ``C * 2^d``."""
        return 2 ** self.spec.ndim * self.channels

    @classmethod
    def from_channels(cls, spec: GridSpec, values: np.ndarray, outside: Sequence[float]) -> "GridField":
        """Builds a field from ``values (*spec.shape, C)`` (float), validating shape and finiteness."""
        values = np.asarray(values)
        if values.ndim != spec.ndim + 1 or tuple(values.shape[:-1]) != spec.shape:
            raise ValueError(f"field values have shape {values.shape}, expected {spec.shape} + (channels,)")
        if not np.all(np.isfinite(values)):
            bad = np.argwhere(~np.isfinite(values))[0]
            raise ValueError(f"field values contain NaN/inf, first at index {tuple(int(i) for i in bad)}")
        channels = values.shape[-1]
        outside = tuple(float(v) for v in outside)
        if len(outside) != channels:
            raise ValueError(f"outside needs {channels} values, got {len(outside)}")
        pad = [(0, 1) if p else (0, 0) for p in spec.periodic] + [(0, 0)]
        padded = np.pad(values.astype(np.float32), pad, mode="wrap")
        field = cls(jnp.zeros((0,), jnp.float32), spec, channels, outside)
        cells = field.cell_shape
        rows = np.stack([padded[tuple(slice(b, b + n) for b, n in zip(corner, cells))]
                         for corner in _corners(spec.ndim)], axis=-1)
        return cls(jnp.asarray(rows.reshape(-1)), spec, channels, outside)

    def locate(self, x: Sequence) -> Cell:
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
                ok = (pos >= 0.0) & (pos <= n - 1.0)
                i0 = jnp.clip(jnp.floor(pos), 0, n - 2)
            inside = ok if inside is None else inside & ok
            frac.append(jnp.clip(pos - i0, 0.0, 1.0))
            lo_idx.append(i0.astype(jnp.int32))
        return Cell(tuple(lo_idx), tuple(frac), inside)

    def row_index(self, cell: Cell):
        """The table row of each query's cell (int32, the query shape)."""
        cells = self.cell_shape
        row = cell.index[0]
        for a in range(1, self.spec.ndim):
            row = row * cells[a] + cell.index[a]
        return row

    def corner_values(self, cell: Cell, channels: Sequence[int]) -> list:
        """``[channel][corner]`` arrays of the query shape, for the requested channels.

        Works with ``self.table`` a JAX array (one gather per query of the contiguous
        span of the row that holds the requested channels, or of the whole row if it
        fits one 64-byte cache line) or a Pallas reference (any object that supports
        ``table[int_array]``: one load per corner and channel).
        """
        row = self.row_index(cell)
        n_corners = 2 ** self.spec.ndim
        if isinstance(jax.typeof(self.table), jax.core.ShapedArray):
            # A row within one cache line is read whole: it costs the same, and lookups of
            # different channels at the same points then share one gather.
            whole = self.row_width * 4 <= 64
            first, last = (0, self.channels - 1) if whole else (min(channels), max(channels))
            span = (last - first + 1) * n_corners
            start = jnp.stack([row.reshape(-1), jnp.full(row.size, first * n_corners, jnp.int32)], -1)
            rows = jax.lax.gather(
                self.table.reshape(-1, self.row_width), start,
                jax.lax.GatherDimensionNumbers(offset_dims=(1,), collapsed_slice_dims=(0,), start_index_map=(0, 1)),
                slice_sizes=(1, span), mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS,
            ).reshape(jnp.shape(row) + (last - first + 1, n_corners))
            return [[rows[..., ch - first, j] for j in range(n_corners)] for ch in channels]
        base = row * self.row_width
        return [[self.table[base + (ch * n_corners + j)] for j in range(n_corners)] for ch in channels]

    def lookup_parts(self, x: Sequence, channels: Sequence[int] | None = None) -> tuple:
        """Interpolates channels at ``x`` given as ``ndim`` arrays of one shape.

        Args:
            x: ``ndim`` coordinate arrays (or scalars) of one shape.
            channels: which channels to read (default all).

        Returns:
            one array of the query shape per requested channel.
        """
        wanted = tuple(range(self.channels)) if channels is None else tuple(channels)
        cell = self.locate(x)
        corners = self.corner_values(cell, wanted)
        return tuple(jnp.where(cell.inside, multilinear(corners[j], cell.frac), self.outside[ch])
                     for j, ch in enumerate(wanted))

    def lookup(self, x) -> jax.Array:
        """Interpolates at ``x (..., ndim)``; returns ``(..., C)``."""
        x = jnp.asarray(x, jnp.float32)
        if x.shape[-1] != self.spec.ndim:
            raise ValueError(f"query points have last axis {x.shape[-1]}, grid has {self.spec.ndim} dims")
        return jnp.stack(self.lookup_parts([x[..., a] for a in range(self.spec.ndim)]), -1)

    def node_values(self) -> np.ndarray:
        """The node values ``(*spec.shape, C)`` as numpy."""
        spec, cells = self.spec, self.cell_shape
        rows = np.asarray(self.table).reshape(cells + (self.channels, 2 ** spec.ndim))
        padded = np.zeros(tuple(n + 1 for n in cells) + (self.channels,), np.float32)
        for j, corner in enumerate(_corners(spec.ndim)):
            padded[tuple(slice(b, b + n) for b, n in zip(corner, cells))] = rows[..., j]
        return padded[tuple(slice(0, n) for n in spec.shape)]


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

    The field's channels are ``V`` and its central-difference gradient at the nodes, so
    value and a smooth gradient come from one trilinear lookup of one row. (The
    interpolant's own gradient, piecewise constant across cells, is not enough for
    ``u*_safe``: adversarial runs through the filter then slide below ``V = 0`` under the
    threshold of :func:`dualguard.filters.recommended_threshold`.) ``V > 0`` is safe.
    Queries outside the grid return ``outside_value < 0`` (unsafe) with a zero gradient.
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

    @property
    def outside_value(self) -> float:
        return self.field.outside[0]

    def values(self) -> np.ndarray:
        """Node values ``(*shape)`` as numpy."""
        return self.field.node_values()[..., 0]

    def node_gradient(self) -> np.ndarray:
        """The stored central-difference gradient at the nodes, ``(*shape, ndim)`` as numpy."""
        return self.field.node_values()[..., 1:]

    def value_and_grad_parts(self, x: Sequence) -> tuple:
        """``(V, (dV/dx_0, ...))`` at ``x`` given as parts."""
        out = self.field.lookup_parts(x)
        return out[0], tuple(out[1:])

    def value_parts(self, x: Sequence):
        """``V`` at ``x`` given as parts (reads only the value channel)."""
        return self.field.lookup_parts(x, channels=(0,))[0]

    def value(self, x) -> jax.Array:
        """``V`` at ``x (..., ndim)``; shape ``(...)``."""
        x = self._points(x)
        return self.value_parts([x[..., a] for a in range(self.spec.ndim)])

    def value_and_grad(self, x) -> tuple[jax.Array, jax.Array]:
        """``V (...)`` and ``grad V (..., ndim)`` at ``x (..., ndim)``."""
        x = self._points(x)
        v, grad = self.value_and_grad_parts([x[..., a] for a in range(self.spec.ndim)])
        return v, jnp.stack(grad, -1)

    def _points(self, x):
        x = jnp.asarray(x, jnp.float32)
        if x.shape[-1] != self.spec.ndim:
            raise ValueError(f"query points have last axis {x.shape[-1]}, grid has {self.spec.ndim} dims")
        return x
