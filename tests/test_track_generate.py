"""Random tracks, the periodic spline and tracks from straights and corners."""

import math

import numpy as np
import pytest
import shapely

from dualguard.track import CarEnvelope, Track, TrackError, closed_path, generate_track, resample_closed
from dualguard.track.generate import _straightest_index
from dualguard.track.geometry import drivability

SIZE, WIDTHS, LENGTHS = (8.0, 6.0), (0.9, 1.3), (14.0, 30.0)


def check_generated(tracks):
    """Independent checks of a batch: closed, evenly spaced, simple, drivable, in bounds."""
    for t in tracks:
        c = t.centerline
        step = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)
        assert step.max() < 1.01 * 0.05 and step.min() > 0.99 * 0.05, t.name
        assert LENGTHS[0] <= t.length <= LENGTHS[1]
        w = t.width_left + t.width_right
        assert WIDTHS[0] - 1e-9 <= w.min() and w.max() <= WIDTHS[1] + 1e-9
        lo, hi = t.bounds
        assert np.all(hi - lo <= SIZE) and np.allclose((lo + hi) / 2, 0.0)
        d = drivability(c, t.width_left, t.width_right)
        assert d.ok and d.slack.min() >= 0
        assert (d.radius - d.fold_required).min() >= 0.1
    rings = [shapely.LinearRing(t.centerline) for t in tracks]
    bands = [shapely.Polygon(*(lambda a, b: (a, [b]))(*sorted((t.left_boundary, t.right_boundary),
             key=lambda p: -abs(shapely.Polygon(p).area)))) for t in tracks]
    assert shapely.is_simple(rings).all()
    assert shapely.is_valid(bands).all()


def test_ten_seeds_valid_and_deterministic():
    tracks = [generate_track(s) for s in range(10)]
    check_generated(tracks)
    again = [generate_track(s) for s in range(10)]
    assert [t.fingerprint() for t in tracks] == [t.fingerprint() for t in again]
    assert len({t.fingerprint() for t in tracks}) == 10
    assert {t.is_ccw for t in tracks} == {True, False}
    assert tracks[3].name == "gen_3" and generate_track(3, name="x").name == "x"


def test_hundred_seeds_valid():
    check_generated([generate_track(s) for s in range(10, 110)])


def test_generator_options_and_failures():
    t = generate_track(0, size=(10.0, 8.0), width_range=(1.2, 1.4), length_range=(20.0, 30.0))
    assert 20.0 <= t.length <= 30.0 and (t.width_left + t.width_right).min() >= 1.2 - 1e-9
    with pytest.raises(TrackError, match=r"generate_track\(seed=1\): no valid track in 5 attempts"):
        generate_track(1, size=(3.0, 3.0), max_attempts=5)
    with pytest.raises(ValueError, match="width_min <= width_max"):
        generate_track(0, width_range=(1.3, 0.9))


def test_loops_shorter_than_the_straightest_metre():
    # 10 points 5 cm apart: a 0.5 m loop, shorter than the 1 m window.
    assert 0 <= _straightest_index(np.r_[np.ones(7), 0.0, np.ones(2)], 0.05) < 10
    assert _straightest_index(np.zeros(1), 0.05) == 0
    with pytest.raises(TrackError, match=r"generate_track\(seed=5\): no valid track in 200 attempts; last "
                       r"rejection: lap length 0.\d+ m outside \[14.0, 30.0\]"):
        generate_track(5, size=(1.0, 1.0), width_range=(0.9, 0.95))


def test_resample_closed_circle():
    th = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    pts, vals = resample_closed(np.stack([np.cos(th), np.sin(th)], axis=1) * 2.0, 0.05,
                                np.stack([np.full(24, 0.4), 0.5 + 0.1 * np.sin(th)], axis=1))
    assert pts.shape == (251, 2) and vals.shape == (251, 2)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 2.0, atol=5e-5)
    np.testing.assert_allclose(pts[0], [2.0, 0.0], atol=1e-12)
    step = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    assert np.ptp(step) < 1e-6
    np.testing.assert_allclose(vals[:, 0], 0.4, atol=1e-12)
    phi = np.arctan2(pts[:, 1], pts[:, 0])
    np.testing.assert_allclose(vals[:, 1], 0.5 + 0.1 * np.sin(phi), atol=1e-4)
    with pytest.raises(TrackError, match="coincide"):
        resample_closed(np.array([[0, 0], [1, 0], [1, 0], [0, 1]]), 0.05)
    with pytest.raises(TrackError, match="loop.csv: a 3.414 m loop at 1e-06 m spacing would have"):
        resample_closed(np.array([[0, 0], [1, 0], [0, 1]]), 1e-6, source="loop.csv")
    for spacing in (0.0, float("nan")):
        with pytest.raises(TrackError, match="loop.csv: resampling spacing must be positive"):
            resample_closed(np.array([[0, 0], [1, 0], [0, 1]]), spacing, source="loop.csv")


def test_closed_path_builds_exact_corners():
    pieces = [("straight", 1.0), ("corner", 90, 1.0, 0.4), ("straight", 1.0), ("corner", 90, 1.0, 0.4),
              ("straight", 2.0), ("corner", 90, 0.8, 0.4), ("straight", 1.0), ("corner", 90, 0.8, 0.4)]
    pts = closed_path(pieces, close=(0, 2))
    np.testing.assert_allclose(pts[0], [0.0, 0.0], atol=1e-12)
    assert np.linalg.norm(pts[-1] - pts[0]) == pytest.approx(0.05, rel=1e-3)
    step = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    assert np.ptp(step) < 1e-3
    t = Track("p", pts, np.full(len(pts), 0.3), np.full(len(pts), 0.3))
    assert t.min_radius == pytest.approx(0.8, rel=2e-3)
    assert np.sum(t.curvature * np.diff(t.s)) == pytest.approx(2 * math.pi, abs=1e-3)
    with pytest.raises(ValueError, match="sum to"):
        closed_path(pieces[:-1], close=(0, 2))
    with pytest.raises(ValueError, match="parallel"):
        closed_path([("straight", 1), ("corner", 180, 1, 0.2), ("straight", 1), ("corner", 180, 1, 0.2)],
                    close=(0, 2))
    with pytest.raises(ValueError, match="adjust the design"):
        closed_path(pieces[:6] + [("straight", 0.1)] + pieces[7:], close=(0, 2))


def test_car_envelope_drives_the_rule():
    t = generate_track(4)
    wide_car = CarEnvelope(footprint_radius=0.6)
    assert not t.drivability(car=wide_car).ok
