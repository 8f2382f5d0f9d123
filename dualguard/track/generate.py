"""Building tracks: periodic-spline resampling, tracks from control points, random tracks.

Every track that is built from sparse points goes through :func:`resample_closed`, a
periodic C2 cubic spline (chord-length parameter) sampled at uniform arc length, so the
stored centre line is smooth and evenly spaced.
"""

from __future__ import annotations

import math

import numpy as np

from dualguard.track.geometry import (DEFAULT_MARGIN, MIN_POINTS, Track, TrackError, check_drivable,
                                      check_track_name, vertex_frames)

DEFAULT_SPACING = 0.05
# Most points a resampled centre line may have (a 20 km loop at 10 cm).
MAX_POINTS = 200_000


def _solve_cyclic_tridiagonal(lower: np.ndarray, diag: np.ndarray, upper: np.ndarray,
                              rhs: np.ndarray) -> np.ndarray:
    """Solves ``lower[i] x[i-1] + diag[i] x[i] + upper[i] x[i+1] = rhs[i]`` (indices mod K).

    ``lower, diag, upper (K,)``, ``rhs (K, C)``; Sherman-Morrison around the Thomas
    algorithm, O(K). The matrix must be diagonally dominant (true for spline systems).
    """
    k = len(diag)
    gamma = -diag[0]
    b = diag.astype(np.float64).copy()
    b[0] -= gamma
    b[-1] -= upper[-1] * lower[0] / gamma
    u = np.zeros(k)
    u[0], u[-1] = gamma, upper[-1]
    r = np.concatenate([rhs, u[:, None]], axis=1)
    c = np.zeros(k)
    for i in range(k):
        denom = b[i] - (lower[i] * c[i - 1] if i else 0.0)
        c[i] = upper[i] / denom
        r[i] = (r[i] - (lower[i] * r[i - 1] if i else 0.0)) / denom
    for i in range(k - 2, -1, -1):
        r[i] -= c[i] * r[i + 1]
    x, z = r[:, :-1], r[:, -1]
    fact = (x[0] + lower[0] * x[-1] / gamma) / (1.0 + z[0] + lower[0] * z[-1] / gamma)
    return x - z[:, None] * fact[None, :]


class _PeriodicSpline:
    """Interpolating periodic cubic spline through ``(K, C)`` values at knots ``t (K,)``."""

    def __init__(self, t: np.ndarray, h: np.ndarray, values: np.ndarray):
        self.t, self.h, self.values = t, h, values
        h_prev = np.roll(h, 1)
        slope = (np.roll(values, -1, axis=0) - values) / h[:, None]
        rhs = 6.0 * (slope - np.roll(slope, 1, axis=0))
        self.m = _solve_cyclic_tridiagonal(h_prev, 2.0 * (h_prev + h), h, rhs)

    def __call__(self, u: np.ndarray) -> np.ndarray:
        k = len(self.t)
        i = np.clip(np.searchsorted(self.t, u, side="right") - 1, 0, k - 1)
        j = (i + 1) % k
        h = self.h[i][:, None]
        a = (self.t[i][:, None] + h - u[:, None]) / h
        b = 1.0 - a
        return (a * self.values[i] + b * self.values[j]
                + ((a ** 3 - a) * self.m[i] + (b ** 3 - b) * self.m[j]) * h * h / 6.0)


def resample_closed(points: np.ndarray, spacing: float = DEFAULT_SPACING, values: np.ndarray | None = None,
                    *, source: str = "points") -> tuple[np.ndarray, np.ndarray | None]:
    """Resamples a closed curve at uniform arc length through a periodic cubic spline.

    Args:
      points: ``(K, 2)`` closed loop (last point not repeated), ``K >= 3``.
      spacing: target distance between output points, metres.
      values: optional ``(K, C)`` per-point values (e.g. widths) splined alongside.
      source: names the input in error messages.

    Returns:
      ``(M, 2)`` points starting at ``points[0]`` with ``M = max(8, round(length /
      spacing))``, and ``(M, C)`` values (or None).
    """
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
        raise TrackError(f"{source}: need at least 3 points of shape (K, 2) to spline, got {p.shape}")
    if not (math.isfinite(spacing) and spacing > 0):
        raise TrackError(f"{source}: resampling spacing must be positive, got {spacing!r}")
    length = float(np.sum(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)))
    if length / spacing > MAX_POINTS:
        raise TrackError(f"{source}: a {length:.4g} m loop at {spacing:g} m spacing would have "
                         f"{length / spacing:,.0f} points, more than {MAX_POINTS:,}; use a larger spacing")
    v = np.zeros((len(p), 0)) if values is None else np.asarray(values, np.float64).reshape(len(p), -1)
    if not (np.isfinite(p).all() and np.isfinite(v).all()):
        raise TrackError(f"{source}: points or values contain NaN or inf")
    h = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    if (h < 1e-9).any():
        i = int(np.argmax(h < 1e-9))
        raise TrackError(f"{source}: points {i} and {(i + 1) % len(p)} coincide")
    t = np.concatenate([[0.0], np.cumsum(h)[:-1]])
    spline = _PeriodicSpline(t, h, np.concatenate([p, v], axis=1))
    period = float(h.sum())
    dense_u = np.linspace(0.0, period, max(16 * len(p), int(math.ceil(8 * period / spacing))) + 1)
    dense = spline(dense_u[:-1])[:, :2]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0, append=dense[:1]), axis=1))])
    m = max(MIN_POINTS, int(round(arc[-1] / spacing)))
    u = np.interp(np.arange(m) * arc[-1] / m, arc, dense_u)
    out = spline(u)
    return out[:, :2], (None if values is None else out[:, 2:])


def _widths(value, k: int, name: str) -> np.ndarray:
    w = np.asarray(value, np.float64)
    if w.ndim == 0:
        w = np.full(k, float(w))
    if w.shape != (k,):
        raise ValueError(f"{name} must be a number or have shape ({k},), got {w.shape}")
    return w


def track_from_controls(name: str, controls: np.ndarray, width_left=0.5, width_right=0.5, *,
                        spacing: float = DEFAULT_SPACING, description: str = "", source: str = "") -> Track:
    """A track through sparse control points, smoothed by the periodic spline.

    Args:
      name: track name.
      controls: ``(K, 2)`` closed loop of control points in driving order.
      width_left, width_right: numbers or ``(K,)`` widths at the control points,
        splined along with the centre line.
      spacing: output point spacing, metres.
    """
    c = np.asarray(controls, np.float64)
    k = len(c)
    w = np.stack([_widths(width_left, k, "width_left"), _widths(width_right, k, "width_right")], axis=1)
    pts, wv = resample_closed(c, spacing, w, source=source or f"track {name!r}")
    return Track(name, pts, wv[:, 0], wv[:, 1], description=description, source=source)


def _straightest_index(curvature: np.ndarray, spacing: float) -> int:
    """Index of the middle of the straightest metre of a closed loop.

    ``curvature (N,)`` at points about ``spacing`` apart; the least mean ``|curvature|``
    over a window of one metre (the whole loop when it is shorter) picks the index.
    """
    window = min(len(curvature), max(1, int(round(1.0 / spacing))))
    kernel = np.ones(window) / window
    k = np.abs(curvature)
    smooth = np.convolve(np.concatenate([k[-window:], k, k[:window]]), kernel, mode="same")[window:-window]
    return int(np.argmin(smooth))


def _random_loop(rng: np.random.Generator, size: tuple[float, float], wmax: float, num_lobes: tuple[int, int],
                 spacing: float) -> np.ndarray:
    """A smooth random closed curve ``(M, 2)`` filling most of ``size``.

    A polar curve ``r(phi) = 1 + sum_m a_m cos(m phi + p_m)`` (modes 2 to ``lobes``,
    amplitudes falling as ``m^-1.5``) on an ellipse, scaled into the box, in a random
    direction of travel.
    """
    lobes = int(rng.integers(num_lobes[0], num_lobes[1] + 1))
    modes = np.arange(2, lobes + 1)
    amp = rng.uniform(0.0, 0.9, len(modes)) * modes ** -1.5
    phase = rng.uniform(0.0, 2.0 * np.pi, len(modes))
    phi = np.linspace(0.0, 2.0 * np.pi, 96, endpoint=False)
    r = 1.0 + (amp[:, None] * np.cos(modes[:, None] * phi + phase[:, None])).sum(axis=0)
    aspect = rng.uniform(0.6, 1.0)
    loop = np.stack([r * np.cos(phi), aspect * r * np.sin(phi)], axis=1)
    fill = rng.uniform(0.8, 1.0)
    loop *= fill * np.min((np.asarray(size) - wmax) / np.ptp(loop, axis=0))
    if rng.integers(2):
        loop = loop[::-1]
    return resample_closed(loop, spacing)[0]


def _random_width(rng: np.random.Generator, pts: np.ndarray, wmin: float, wmax: float) -> np.ndarray:
    """Total width ``(M,)`` varying smoothly (three Fourier modes in arc length)."""
    seg = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)[:-1]]) / seg.sum()
    modes = np.arange(1, 4)
    amp = rng.uniform(0.0, 1.0, 3) / modes
    phase = rng.uniform(0.0, 2.0 * np.pi, 3)
    wave = (amp[:, None] * np.sin(2.0 * np.pi * modes[:, None] * s + phase[:, None])).sum(axis=0)
    half = rng.uniform(0.0, (wmax - wmin) / 2.0)
    mid = rng.uniform(wmin + half, wmax - half)
    return mid + half * wave / max(np.abs(wave).max(), 1e-12)


def generate_track(seed: int, *, size: tuple[float, float] = (8.0, 6.0),
                   width_range: tuple[float, float] = (0.9, 1.3),
                   length_range: tuple[float, float] = (14.0, 30.0),
                   num_lobes: tuple[int, int] = (2, 6), margin: float = DEFAULT_MARGIN,
                   min_boundary_radius: float = 0.1, spacing: float = DEFAULT_SPACING, max_attempts: int = 200,
                   name: str | None = None) -> Track:
    """A random closed track, deterministic in ``seed``.

    The centre line is a smooth random polar curve (an ellipse with 2 to ``num_lobes``
    Fourier lobes) scaled to fill most of ``size``; the total width varies smoothly (a
    few Fourier modes) inside ``width_range`` and is split evenly between the sides.
    Candidates are drawn until one fits ``size`` (boundaries included, centred on the
    origin), has a lap length in ``length_range`` and passes the :class:`Track` checks
    (simple, drivable with ``margin``). Index 0 sits on the straightest metre of the
    lap; the direction is random.

    Args:
      seed: seed of the ``numpy.random.Generator``.
      size: ``(x, y)`` metres of the box the track must fit.
      width_range: ``(min, max)`` total width, metres.
      length_range: ``(min, max)`` lap length, metres.
      num_lobes: ``(min, max)`` highest Fourier mode of the shape (inclusive).
      margin: drivability margin (see :func:`dualguard.track.geometry.drivability`).
      min_boundary_radius: least radius of the inner boundary in any bend, metres; keeps
        kerbs from degenerating into cusps that are valid but fragile.
      spacing: point spacing, metres.
      max_attempts: candidates drawn before giving up with :class:`TrackError`.
      name: track name, default ``"gen_<seed>"``.
    """
    sx, sy = (float(v) for v in size)
    wmin, wmax = (float(v) for v in width_range)
    lmin, lmax = (float(v) for v in length_range)
    num_lobes = tuple(int(v) for v in num_lobes)
    if not (0 < wmin <= wmax and 0 < lmin <= lmax and sx > wmax and sy > wmax and 2 <= num_lobes[0] <= num_lobes[1]):
        raise ValueError(f"generate_track needs 0 < width_min <= width_max < size, 0 < length_min <= "
                         f"length_max and 2 <= num_lobes; got size {size}, width_range {width_range}, "
                         f"length_range {length_range}, num_lobes {num_lobes}")
    name = name or f"gen_{seed}"
    check_track_name(name, f"generate_track(seed={seed})")  # before any candidate is drawn
    rng = np.random.default_rng(seed)
    last = "no candidate drawn"
    for _ in range(max_attempts):
        pts = _random_loop(rng, (sx, sy), wmax, num_lobes, spacing)
        width = _random_width(rng, pts, wmin, wmax)
        length = float(np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1).sum())
        if not lmin <= length <= lmax:
            last = f"lap length {length:.2f} m outside [{lmin}, {lmax}]"
            continue
        _, normal, curvature = vertex_frames(pts)
        start = _straightest_index(curvature, spacing)
        pts, width, normal = (np.roll(a, -start, axis=0) for a in (pts, width, normal))
        both = np.concatenate([pts + 0.5 * width[:, None] * normal, pts - 0.5 * width[:, None] * normal])
        lo, hi = both.min(axis=0), both.max(axis=0)
        if np.any(hi - lo > (sx, sy)):
            last = f"footprint {hi[0] - lo[0]:.2f} x {hi[1] - lo[1]:.2f} m exceeds size {sx} x {sy}"
            continue
        pts = pts - (lo + hi) / 2.0
        try:
            d = check_drivable(pts, width / 2, width / 2, margin=margin, source=name)
            kerb = d.radius - d.fold_required
            if kerb.min() < min_boundary_radius:
                i = int(np.argmin(kerb))
                raise TrackError(f"{name}: inner boundary radius {kerb[i]:.3f} m < {min_boundary_radius} m "
                                 f"at index {i}")
            return Track(name, pts, width / 2, width / 2, description=f"generate_track(seed={seed})",
                         source=f"generate_track(seed={seed})")
        except TrackError as e:
            last = str(e)
    raise TrackError(f"generate_track(seed={seed}): no valid track in {max_attempts} attempts; last "
                     f"rejection: {last}. Widen size or length_range, or narrow width_range")


def _curvature_profile(pieces, lengths, ds: float) -> tuple[np.ndarray, np.ndarray]:
    """Curvature ``(M,)`` at samples ``ds`` apart and the piece index ``(M,)`` of each."""
    kappa, owner = [], []
    for idx, (piece, length) in enumerate(zip(pieces, lengths)):
        m = max(1, int(round(length / ds)))
        if piece[0] == "straight":
            k = np.zeros(m)
        else:
            _, angle, radius, ramp = piece
            u = (np.arange(m) + 0.5) * ds
            rise = np.clip(np.minimum(u, m * ds - u) / ramp, 0.0, 1.0) if ramp > 0 else np.ones(m)
            k = 0.5 * (1.0 - np.cos(np.pi * rise)) / radius
            k *= math.radians(angle) / (k.sum() * ds)
        kappa.append(k)
        owner.append(np.full(m, idx))
    return np.concatenate(kappa), np.concatenate(owner)


def closed_path(pieces, close: tuple[int, int], *, spacing: float = DEFAULT_SPACING) -> np.ndarray:
    """A closed centre line from straights and corners, starting at the origin heading +x.

    Args:
      pieces: sequence of ``("straight", length)`` and ``("corner", angle_deg, radius,
        ramp)``: a corner turns by ``angle_deg`` (positive left) at ``radius`` on its
        apex, easing in and out over ``ramp`` metres with a raised-cosine curvature (a
        smooth, clothoid-like entry); its length follows from angle, radius and ramp.
        Corner angles must sum to 360 (counter-clockwise) or -360 degrees.
      close: indices of two straights, not parallel, whose lengths are solved so that
        the path closes; their given lengths are ignored.
      spacing: output point spacing, metres.

    Returns:
      ``(M, 2)`` points of the closed loop.
    """
    pieces = [tuple(p) for p in pieces]
    total = sum(p[1] for p in pieces if p[0] == "corner")
    if not math.isclose(abs(total), 360.0, abs_tol=1e-9):
        raise ValueError(f"corner angles must sum to +-360 degrees, got {total}")
    lengths = []
    for p in pieces:
        if p[0] == "straight":
            lengths.append(float(p[1]))
        elif p[0] == "corner":
            _, angle, radius, ramp = p
            arc = abs(math.radians(angle)) * radius
            if arc < ramp:
                raise ValueError(f"corner {p}: the ramp {ramp} m is longer than the turn allows ({arc:.3f} m)")
            lengths.append(arc + ramp)
        else:
            raise ValueError(f"unknown piece {p!r}; use ('straight', length) or ('corner', angle, radius, ramp)")
    ds = spacing / 50.0

    def trace(lengths):
        kappa, owner = _curvature_profile(pieces, lengths, ds)
        theta = np.concatenate([[0.0], np.cumsum(kappa * ds)])[:-1] + 0.5 * kappa * ds
        return theta, owner

    theta, owner = trace([1.0 if i in close else v for i, v in enumerate(lengths)])
    unit = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    dirs = [unit[owner == i][0] for i in close]
    rest = (unit * ds)[~np.isin(owner, close)].sum(axis=0)
    basis = np.stack(dirs, axis=1)
    if abs(np.linalg.det(basis)) < 1e-6:
        raise ValueError(f"the closing straights {close} are parallel; pick two that are not")
    solved = np.linalg.solve(basis, -rest)
    if (solved <= 0).any():
        raise ValueError(f"closing the path needs straights {close} of lengths {solved.round(3).tolist()}; "
                         f"adjust the design")
    for i, v in zip(close, solved):
        lengths[i] = float(v)
    theta, _ = trace(lengths)
    steps = np.stack([np.cos(theta), np.sin(theta)], axis=1) * ds
    xy = np.concatenate([[np.zeros(2)], np.cumsum(steps, axis=0)])
    xy -= np.linspace(0.0, 1.0, len(xy))[:, None] * xy[-1]
    arc = np.arange(len(xy)) * ds
    m = max(MIN_POINTS, int(round(arc[-1] / spacing)))
    s = np.arange(m) * arc[-1] / m
    return np.stack([np.interp(s, arc, xy[:, 0]), np.interp(s, arc, xy[:, 1])], axis=1)
