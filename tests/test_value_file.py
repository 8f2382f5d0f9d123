"""Value files: round trip, fingerprints, stale and corrupted files, external grids, the cache."""

import functools
import hashlib
import json
import math
import os
import pathlib
import subprocess
import sys
import time

import numpy as np
import pytest

from dualguard.cache import cached_path, cached_value_file
from dualguard.grid import GridSpec, ValueGrid
from dualguard.value_file import (StaleValueFileError, fingerprint, load_external_grid,
                                  load_external_grid_with_digest, load_value_file,
                                  save_value_file)

SPEC = GridSpec.from_bounds((-1, -1, -math.pi), (1, 1, math.pi), (9, 7, 8), (False, False, True))
RECIPE = {"model": {"model": "DubinsCar", "speed": 2.0}, "grid": SPEC.to_dict(), "failure": "disc r=0.5"}


def _grid(seed=0):
    return ValueGrid.from_values(SPEC, np.random.default_rng(seed).normal(size=SPEC.shape))


def test_round_trip_and_fingerprint(tmp_path):
    path = tmp_path / "v.npz"
    fp = save_value_file(path, _grid(), RECIPE, {"converged": True})
    vf = load_value_file(path, expected_fingerprint=fingerprint(RECIPE))
    assert vf.fingerprint == fp == fingerprint(vf.recipe) and vf.info["converged"] is True
    np.testing.assert_allclose(vf.grid.values(), _grid().values(), atol=1e-6)
    assert vf.grid.spec == SPEC


def test_fingerprint_depends_on_every_ingredient():
    changed = [dict(RECIPE, model={"model": "DubinsCar", "speed": 2.1}),
               dict(RECIPE, grid=dict(SPEC.to_dict(), shape=[9, 7, 16])),
               dict(RECIPE, failure="disc r=0.6")]
    assert len({fingerprint(r) for r in changed + [RECIPE]}) == 4
    assert fingerprint(dict(reversed(list(RECIPE.items())))) == fingerprint(RECIPE)


def test_stale_file_names_both_fingerprints_and_the_fix(tmp_path):
    path = tmp_path / "v.npz"
    save_value_file(path, _grid(), RECIPE)
    other = dict(RECIPE, failure="disc r=0.6")
    with pytest.raises(StaleValueFileError) as err:
        load_value_file(path, expected_fingerprint=fingerprint(other), rebuild_hint="dualguard brt rc_lab")
    msg = str(err.value)
    assert fingerprint(RECIPE) in msg and fingerprint(other) in msg and "dualguard brt rc_lab" in msg
    assert str(path) in msg


def test_corrupted_and_missing_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="no value file"):
        load_value_file(tmp_path / "missing.npz", rebuild_hint="dualguard brt x")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable dualguard value file"):
        load_value_file(bad)
    path = tmp_path / "v.npz"
    save_value_file(path, _grid(), RECIPE)
    with np.load(path) as z:
        arrays = dict(z)
    arrays["values"] = arrays["values"] + 1.0
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="checksum"):
        load_value_file(path)


def _edited(path, tmp_path, **members):
    """A copy of the value file at ``path`` with ``members`` replaced."""
    with np.load(path) as z:
        arrays = dict(z)
    edited = tmp_path / "edited.npz"
    np.savez(edited, **dict(arrays, **{k: np.asarray(v) for k, v in members.items()}))
    return edited


def test_edited_axes_outside_value_or_format_are_refused(tmp_path):
    """The checksum covers what the grid is built from, not the values alone: a file whose
    axes were shifted, or whose outside value was made safe, is refused, as is one of an
    older format (which the cache then rebuilds)."""
    path = tmp_path / "v.npz"
    save_value_file(path, _grid(), RECIPE)
    shifted = dict(SPEC.to_dict(), lo=[SPEC.lo[0] + 1.0, *SPEC.lo[1:]])
    for members in ({"spec": json.dumps(shifted)}, {"outside_value": np.float64(-1e-6)}):
        with pytest.raises(ValueError, match="do not match their checksum") as err:
            load_value_file(_edited(path, tmp_path, **members), expected_fingerprint=fingerprint(RECIPE))
        assert "edited" in str(err.value)
    with pytest.raises(ValueError, match=r"format version 1, this dualguard reads 2; rebuild it"):
        load_value_file(_edited(path, tmp_path, format_version=np.int64(1)))


def test_a_grid_other_than_its_recipes_is_refused(tmp_path):
    """A file whose checksum is right but whose axes are not the ones its recipe names."""
    path = tmp_path / "v.npz"
    other = GridSpec.from_bounds((0, -1, -math.pi), (2, 1, math.pi), SPEC.shape, SPEC.periodic)
    save_value_file(path, ValueGrid.from_values(other, np.ones(SPEC.shape)), RECIPE)
    with pytest.raises(ValueError, match="grid axes are not those of its recipe"):
        load_value_file(path, expected_fingerprint=fingerprint(RECIPE))


def _damaged_copies(path, tmp_path):
    """``path`` cut short, and with one byte of a stored member flipped (a bad CRC)."""
    data = path.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0xFF
    bad_crc = tmp_path / "bad_crc.npz"
    bad_crc.write_bytes(bytes(flipped))
    return cut, bad_crc


def test_truncated_and_damaged_files_name_the_file(tmp_path):
    path = tmp_path / "v.npz"
    save_value_file(path, _grid(), RECIPE)
    for damaged in _damaged_copies(path, tmp_path):
        with pytest.raises(ValueError, match="not a readable dualguard value file") as err:
            load_value_file(damaged)
        assert str(damaged) in str(err.value)
    ext = tmp_path / "ext.npz"
    np.savez(ext, values=np.zeros((9, 7, 8)), x=np.linspace(-1, 1, 9), y=np.linspace(-1, 1, 7),
             theta=np.linspace(-math.pi, math.pi, 8, endpoint=False))
    for damaged in _damaged_copies(ext, tmp_path):
        with pytest.raises(ValueError, match="not a readable value grid") as err:
            load_external_grid(damaged)
        assert str(damaged) in str(err.value)


@pytest.mark.parametrize("content", [b"# dualguard\nA README, not a grid.\n", b"\x80\x04K\x01.", b""])
def test_a_file_that_is_no_npz_is_named_as_such(tmp_path, content):
    """Text, a pickle or an empty file: said to be no .npz archive, without numpy's advice
    to load it with allow_pickle."""
    path = tmp_path / "grid.npz"
    path.write_bytes(content)
    for load in (load_value_file, load_external_grid):
        with pytest.raises(ValueError, match="not an .npz archive") as err:
            load(path)
        assert str(path) in str(err.value) and "pickle" not in str(err.value)


def test_a_cache_folder_that_is_a_file_names_the_variable(tmp_path, monkeypatch):
    (tmp_path / "notadir").write_text("x")
    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path / "notadir"))
    with pytest.raises(OSError, match=f"DUALGUARD_CACHE={tmp_path / 'notadir'}: cannot keep the BRT cache there"):
        cached_path("t", RECIPE)


def test_cache_rebuilds_a_truncated_file(tmp_path, monkeypatch):
    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path))
    path = cached_path("t", RECIPE)
    save_value_file(path, _grid(), RECIPE)
    path.write_bytes(path.read_bytes()[:100])
    messages = []
    vf = cached_value_file("t", RECIPE, lambda: (_grid(3), {}), log=messages.append)
    assert "rebuilding" in messages[0] and str(path) in messages[0]
    np.testing.assert_allclose(vf.grid.values(), _grid(3).values(), atol=1e-6)


def test_cache_reuses_matching_and_rebuilds_stale(tmp_path, monkeypatch):
    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path))
    builds = []

    def build():
        builds.append(1)
        return _grid(len(builds)), {"n": len(builds)}

    a = cached_value_file("t", RECIPE, build, log=lambda m: None)
    b = cached_value_file("t", RECIPE, build, log=lambda m: None)
    assert len(builds) == 1 and a.fingerprint == b.fingerprint
    c = cached_value_file("t", dict(RECIPE, failure="other"), build, log=lambda m: None)
    assert len(builds) == 2 and c.fingerprint != a.fingerprint
    explicit = tmp_path / "explicit.npz"
    cached_value_file("t", RECIPE, build, path=explicit, log=lambda m: None)
    with pytest.raises(StaleValueFileError, match="pass --rebuild"):
        cached_value_file("t", dict(RECIPE, failure="third"), build, path=explicit, log=lambda m: None)
    assert len(builds) == 3 and load_value_file(explicit).fingerprint == fingerprint(RECIPE)
    messages = []
    cached_value_file("t", dict(RECIPE, failure="third"), build, path=explicit, rebuild=True, log=messages.append)
    assert len(builds) == 4 and "does not match" in messages[0]
    assert not list(tmp_path.glob(".*.tmp"))


def test_an_explicit_file_that_is_not_a_value_file_is_never_overwritten(tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes")
    for rebuild in (False, True):
        with pytest.raises(ValueError, match="refusing to overwrite"):
            cached_value_file("t", RECIPE, lambda: (_grid(), {}), path=notes, rebuild=rebuild, log=lambda m: None)
    assert notes.read_text() == "my notes"


def test_external_grid(tmp_path):
    x = np.linspace(-1, 1, 9)
    y = np.linspace(-1, 1, 7)
    theta = np.linspace(-math.pi, math.pi, 9)  # with the repeated end point, as helperOC writes it
    values = np.random.default_rng(0).normal(size=(9, 7, 9))
    values[:, :, -1] = values[:, :, 0]
    path = tmp_path / "ext.npz"
    np.savez(path, values=values, x=x, y=y, theta=theta)
    grid = load_external_grid(path)
    assert grid.spec.shape == (9, 7, 8) and grid.spec.periodic == (False, False, True)
    same, digest = load_external_grid_with_digest(path)
    assert digest == hashlib.sha256(path.read_bytes()).hexdigest()
    np.testing.assert_array_equal(same.values(), grid.values())
    np.testing.assert_allclose(grid.values(), values[:, :, :-1], atol=1e-6)
    np.savez(path, values=values, x=x[::-1], y=y, theta=theta)
    with pytest.raises(ValueError, match="increasing"):
        load_external_grid(path)
    np.savez(path, values=values, x=x, y=y)
    with pytest.raises(ValueError, match="missing"):
        load_external_grid(path)


@pytest.mark.parametrize("member, payload", [("spec", json.dumps([1, 2])), ("format_version", [1, 1])])
def test_a_member_of_the_wrong_type_is_an_unreadable_file(tmp_path, member, payload):
    path = tmp_path / "v.npz"
    save_value_file(path, _grid(), RECIPE)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    bad = tmp_path / "bad.npz"
    np.savez(bad, **dict(arrays, **{member: np.array(payload)}))
    with pytest.raises(ValueError, match=f"{bad}: not a readable dualguard value file"):
        load_value_file(bad)


BUILD_ONCE = r"""
import math, os, pathlib, sys, time
import numpy as np
from dualguard.cache import cached_value_file
from dualguard.grid import GridSpec, ValueGrid

builds, messages = sys.argv[1:]
spec = GridSpec.from_bounds((-1, -1, -math.pi), (1, 1, math.pi), (9, 7, 8), (False, False, True))

def log(message):
    with open(messages, "a") as f:
        f.write(message + "\n")

def build():  # holds on until another process says it waits (at most 60 s)
    with open(builds, "a") as f:
        f.write(f"{os.getpid()}\n")
    deadline = time.monotonic() + 60
    while "waiting" not in pathlib.Path(messages).read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    return ValueGrid.from_values(spec, np.zeros(spec.shape)), {}

print(cached_value_file("t", {"recipe": "shared"}, build, log=log).fingerprint)
"""


def test_two_processes_asking_for_one_missing_file_build_it_once(tmp_path):
    """A second process asking while the first builds waits for that file and loads it."""
    builds, messages = tmp_path / "builds.txt", tmp_path / "messages.txt"
    messages.touch()
    env = dict(os.environ, DUALGUARD_CACHE=str(tmp_path / "cache"), JAX_PLATFORMS="cpu")
    run = functools.partial(subprocess.Popen, [sys.executable, "-c", BUILD_ONCE, str(builds), str(messages)],
                            stdout=subprocess.PIPE, text=True, env=env, cwd=pathlib.Path(__file__).parents[1])
    first = run()
    deadline = time.monotonic() + 120
    while not (builds.exists() and builds.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    second = run()
    outputs = [p.communicate(timeout=180)[0].split() for p in (first, second)]
    assert builds.read_text().split() == [str(first.pid)]
    assert messages.read_text().startswith("waiting for another process building")
    assert outputs[0] == outputs[1] and len(outputs[0][0]) == 16
