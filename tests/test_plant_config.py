"""Plant and randomisation settings: bad values raise clear ``ValueError`` s when built."""

from __future__ import annotations

import importlib.util
import math

import jax
import pytest

from models import model_path
from sim import plant as P
from sim import randomize as R


def _car_xml(**replace: str) -> str:
    xml = model_path("rc_car.xml").read_text()
    for old, new in replace.items():
        assert old in xml
        xml = xml.replace(old, new)
    return xml


def test_control_dt_must_be_a_multiple_of_physics_dt():
    with pytest.raises(ValueError, match="integer multiple"):
        P.PlantConfig(physics_dt=0.003)
    with pytest.raises(ValueError, match="integer multiple"):
        P.PlantConfig(control_dt=0.02, physics_dt=0.03)
    with pytest.raises(ValueError, match="integer multiple"):
        P.load_plant(P.PlantConfig(control_dt=0.021))
    with pytest.raises(ValueError, match="integer multiple"):
        P.load_plant(xml=_car_xml(**{'timestep="0.004"': 'timestep="0.003"'}))


def test_physics_dt_overrides_the_model_timestep():
    plant = P.load_plant(P.PlantConfig(physics_dt=0.002))
    assert plant.mj_model.opt.timestep == 0.002
    assert plant.n_substeps == 10
    assert P.load_plant().config.physics_dt == pytest.approx(0.004)


def test_unknown_impl_lists_the_valid_ones():
    with pytest.raises(ValueError, match="unknown MJX impl 'cuda'; valid: jax, warp"):
        P.PlantConfig(impl="cuda")


def test_warp_impl_without_warp_lang_says_what_to_install():
    if importlib.util.find_spec("warp") is not None:
        pytest.skip("warp-lang is installed here")
    with pytest.raises(ValueError, match=r"MJX impl 'warp' needs the warp-lang package \(pip install warp-lang\)"):
        P.PlantConfig(impl="warp")


def test_the_batched_env_refuses_the_warp_impl_with_the_reason(monkeypatch):
    from dualguard.track import load_track
    from sim import env

    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(P.importlib.util, "find_spec", lambda name, *a: object() if name == "warp" else
                        real_find_spec(name, *a))
    config = P.PlantConfig(impl="warp")
    with pytest.raises(ValueError, match="MJX impl 'warp' is not supported by the batched environment: .*naconmax"):
        env.make_env(load_track("oval"), plant_config=config)


@pytest.mark.parametrize("kwargs, message", [
    ({"control_dt": 0.0}, "control_dt must be a positive finite number"),
    ({"control_dt": -0.02}, "control_dt must be a positive finite number"),
    ({"physics_dt": float("nan")}, "physics_dt must be a positive finite number"),
    ({"speed_min": 1.5}, "need finite speed_min <= speed_max"),
    ({"speed_max": float("inf")}, "need finite speed_min <= speed_max"),
    ({"steer_max": 0.0}, "steer_max must lie in"), ({"steer_max": 2.0}, "steer_max must lie in"),
])
def test_bad_config_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        P.PlantConfig(**kwargs)


def test_steer_max_beyond_the_steering_range():
    with pytest.raises(ValueError, match="steering range"):
        P.load_plant(P.PlantConfig(steer_max=math.radians(30)))


def test_model_without_the_car_parts():
    with pytest.raises(ValueError, match="no body named 'car'"):
        P.load_plant(xml=_car_xml(**{'<body name="car"': '<body name="truck"'}))
    with pytest.raises(ValueError, match="no actuator named 'drive_rr'"):
        P.load_plant(xml=_car_xml(**{'name="drive_rr"': 'name="motor_rr"'}))


@pytest.mark.parametrize("kwargs, message", [
    ({"mass_scale": (1.2, 0.8)}, "mass_scale must satisfy finite lo <= hi"),
    ({"friction_scale": (0.0, 1.0)}, "friction_scale must be > 0"),
    ({"gain_scale": (1.0, float("nan"))}, "gain_scale must satisfy finite lo <= hi"),
    ({"lag_tau": (-0.1, 0.1)}, "lag_tau must be >= 0"),
])
def test_bad_randomisation_ranges(kwargs, message):
    with pytest.raises(ValueError, match=message):
        R.RandomizationConfig(**kwargs)


def test_default_randomisation_is_nominal():
    sampled = R.sample_params(R.RandomizationConfig(), jax.random.key(3))
    nominal = R.nominal_params()
    for a, b in zip(jax.tree.leaves(sampled), jax.tree.leaves(nominal)):
        assert float(a) == float(b)
