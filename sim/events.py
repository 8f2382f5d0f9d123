"""Race events from the simulator's ground truth: laps, lap times, failures, wrong way.

Pure functions over small pytrees, evaluated every control step inside the jitted
closed loop. Progress is the Frenet arc length of the car's rear-axle centre,
unwrapped across the start line, so a lap is a crossing of a multiple of the track
length and driving backwards is measured, not guessed.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from dualguard.track import TrackGeometry, project, signed_distance

REASONS = ("running", "laps_completed", "off_track", "wrong_way", "time_limit", "unstable")
RUNNING, LAPS_COMPLETED, OFF_TRACK, WRONG_WAY, TIME_LIMIT, UNSTABLE = range(len(REASONS))
FAILURES = (OFF_TRACK, WRONG_WAY, UNSTABLE)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LapState:
    """Progress along the track.

    Attributes:
        s: ``()`` last arc length on the centre line (m, in ``[0, length)``).
        distance: ``()`` unwrapped progress since the start (m; negative = backwards).
        best: ``()`` largest ``distance`` so far.
        laps: ``()`` int32 completed laps.
        last_crossing: ``()`` time of the last start-line crossing (s).
        lap_times: ``(max_laps,)`` lap times (s), NaN until completed.
    """

    s: jax.Array
    distance: jax.Array
    best: jax.Array
    laps: jax.Array
    last_crossing: jax.Array
    lap_times: jax.Array


def lap_init(geom: TrackGeometry, xy, max_laps: int) -> LapState:
    """Lap state for a car at ``xy (2,)`` at time 0."""
    s, _ = project(geom, jnp.asarray(xy, jnp.float32))
    zero = jnp.zeros((), jnp.float32)
    return LapState(s, zero, zero, jnp.zeros((), jnp.int32), zero, jnp.full((max_laps,), jnp.nan, jnp.float32))


def lap_update(geom: TrackGeometry, length: float, state: LapState, xy, t) -> LapState:
    """Advances the lap state to the car at ``xy (2,)`` at time ``t`` (s).

    The start line is ``s = 0`` of the centre line; the car starts just behind or on it,
    so the first lap completes when ``distance`` first exceeds one track length.
    """
    s, _ = project(geom, jnp.asarray(xy, jnp.float32))
    ds = s - state.s
    ds = ds - length * jnp.round(ds / length)
    distance = state.distance + ds
    laps = jnp.maximum(jnp.floor(distance / length), 0).astype(jnp.int32)
    completed = laps > state.laps
    index = jnp.clip(state.laps, 0, state.lap_times.shape[0] - 1)
    lap_times = jnp.where(completed & (state.laps < state.lap_times.shape[0]),
                          state.lap_times.at[index].set(t - state.last_crossing), state.lap_times)
    return LapState(s, distance, jnp.maximum(state.best, distance), jnp.maximum(laps, state.laps),
                    jnp.where(completed, t, state.last_crossing), lap_times)


def footprint_clearance(geom: TrackGeometry, corners) -> tuple[jax.Array, jax.Array]:
    """How far the chassis is from leaving the track, and the worst point.

    The chassis is the convex quadrilateral of its ``corners``. It has left the track
    where a corner is off it, or where the boundary cuts into it between two corners
    (the inner wall of a bend bulging into a side): then a boundary vertex lies inside
    it, and its depth inside counts against the clearance. A straight boundary segment
    cannot enter and leave through one side, so these two cases are all there are.

    Args:
        corners: ``(4, 2)`` chassis corners in world ``(x, y)``, in order round it.

    Returns:
        ``(clearance (), xy (2,))``: ``clearance < 0`` means the footprint left the track;
        ``xy`` is the corner or boundary vertex furthest off it.
    """
    d = signed_distance(geom, corners)
    i = jnp.argmin(d)
    vertices = geom.bnd_a  # (N, 2): every vertex of both boundary loops starts a segment
    edge = jnp.roll(corners, -1, axis=0) - corners
    turn = jnp.sign(jnp.sum(corners[:, 0] * edge[:, 1] - corners[:, 1] * edge[:, 0]))  # +1 if CCW
    normal = turn * jnp.stack([-edge[:, 1], edge[:, 0]], -1) / jnp.linalg.norm(edge, axis=-1, keepdims=True)
    # (N, 4) signed distances of each vertex from each side (> 0 on the inner side)
    depth = jnp.min(jnp.einsum("nkc,kc->nk", vertices[:, None, :] - corners[None], normal), axis=-1)
    j = jnp.argmax(depth)
    cut = depth[j] > 0
    return jnp.where(cut, jnp.minimum(d[i], -depth[j]), d[i]), jnp.where(cut & (-depth[j] < d[i]), vertices[j], corners[i])


def outline_clearance(geom: TrackGeometry, parts) -> tuple[jax.Array, jax.Array]:
    """:func:`footprint_clearance` of a car made of convex parts (the chassis and the
    wheels, ``parts (P, 4, 2)``): the least over the parts, and that part's worst point."""
    clearance, xy = jax.vmap(lambda corners: footprint_clearance(geom, corners))(parts)
    k = jnp.argmin(clearance)
    return clearance[k], xy[k]