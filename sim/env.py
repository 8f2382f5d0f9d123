"""The racing environment: the MJX car on a track, with events from the ground truth.

``reset(env, key) -> EnvState`` and ``step(env, state, u) -> EnvState`` are pure and
jit/vmap-friendly; ``u = (V_cmd, delta_cmd)`` is held for one control period (50 Hz)
with the plant's physics substeps inside. The observation is the planner's state
``(x, y, theta)`` plus the measured speed, with optional Gaussian noise. Failures are
judged on the car's outline (chassis and wheels, as steered) in the MJX state, never on the
planner's model.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from dualguard.track import Track, TrackGeometry
from sim import events, plant as plant_lib, randomize


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static episode settings.

    Attributes:
        laps: the episode ends after this many laps.
        time_limit: seconds before the episode ends (default: 30 s per lap).
        start_speed: the car starts rolling straight at this speed (m/s) on the start line.
        obs_noise: ``(4,)`` std of Gaussian noise on the observed ``(x, y, theta, v)``
            (the planners read ``x, y, theta``; ``v`` is for controllers that read it).
        wrong_way_distance: driving this far (m) back from the best progress is wrong way.
        randomization: domain-randomisation ranges (off by default).
    """

    laps: int = 3
    time_limit: float | None = None
    start_speed: float = 0.7
    obs_noise: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    wrong_way_distance: float = 1.0
    randomization: randomize.RandomizationConfig = randomize.RandomizationConfig()

    def __post_init__(self):
        if not isinstance(self.laps, int) or self.laps < 1:
            raise ValueError(f"laps must be a positive integer, got {self.laps!r}")
        if self.time_limit is not None and not (math.isfinite(self.time_limit) and self.time_limit > 0):
            raise ValueError(f"time_limit must be positive, got {self.time_limit!r}")
        if len(self.obs_noise) != 4 or not all(math.isfinite(s) and s >= 0 for s in self.obs_noise):
            raise ValueError(f"obs_noise needs 4 finite values >= 0, got {self.obs_noise!r}")
        if not (math.isfinite(self.start_speed) and self.start_speed >= 0):
            raise ValueError(f"start_speed must be >= 0, got {self.start_speed!r}")
        if not (math.isfinite(self.wrong_way_distance) and self.wrong_way_distance > 0):
            raise ValueError(f"wrong_way_distance must be positive, got {self.wrong_way_distance!r}")

    @property
    def seconds(self) -> float:
        return self.time_limit if self.time_limit is not None else 30.0 * self.laps


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Env:
    """The plant, the track geometry (both pytrees) and the static settings."""

    plant: plant_lib.Plant
    geom: TrackGeometry
    config: EnvConfig = dataclasses.field(metadata=dict(static=True))
    track_length: float = dataclasses.field(metadata=dict(static=True))
    start_pose: tuple[float, float, float] = dataclasses.field(metadata=dict(static=True))

    @property
    def control_dt(self) -> float:
        return self.plant.config.control_dt

    @property
    def max_steps(self) -> int:
        return episode_steps(self.config, self.control_dt)


def episode_steps(config: EnvConfig, control_dt: float) -> int:
    """Control steps in an episode of ``config`` at ``control_dt``.

    Raises:
        ValueError: the time limit gives no step (it is within rounding of zero).
    """
    steps = int(math.ceil(config.seconds / control_dt - 1e-9))
    if steps < 1:
        raise ValueError(f"time_limit must give at least one control step ({control_dt:g} s each; a part "
                         f"of one counts as one), got {config.seconds!r}")
    return steps


def make_env(track: Track, config: EnvConfig = EnvConfig(), plant: plant_lib.Plant | None = None,
             plant_config: plant_lib.PlantConfig = plant_lib.PlantConfig()) -> Env:
    """Builds the environment for ``track``: by default the MJCF scene of the car on the
    track (surface and walls as visual meshes, car on the start line)."""
    impl = plant.config.impl if plant is not None else plant_config.impl
    if impl != "jax":
        raise ValueError(
            f"MJX impl {impl!r} is not supported by the batched environment: MJX-Warp's Data keeps its "
            "contact and constraint buffers shared across all worlds (naconmax, njmax), so it cannot be "
            "vmapped per episode as this environment does; use impl='jax'")
    episode_steps(config, plant.config.control_dt if plant is not None else plant_config.control_dt)
    if plant is None:
        from sim import scene

        plant = plant_lib.load_plant(plant_config, xml=scene.track_scene_xml(track))
    return Env(plant, track.to_jax(), config, float(track.length), tuple(float(v) for v in track.start_pose))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EnvState:
    """What evolves in an episode.

    Attributes:
        plant: the MJX car state.
        params: this episode's domain-randomisation parameters.
        laps: lap progress.
        step: ``()`` control steps taken.
        done: ``()`` the episode has ended (the state stops changing).
        reason: ``()`` index into :data:`sim.events.REASONS`.
        event_xy: ``(2,)`` where the episode ended badly: the footprint point furthest off
            the track, the car's position on a wrong-way ending, its last finite position
            when the simulation diverged.
        event_time: ``()`` when it ended (s).
        clearance: ``()`` smallest footprint clearance so far (m).
    """

    plant: plant_lib.PlantState
    params: plant_lib.PlantParams
    laps: events.LapState
    step: jax.Array
    done: jax.Array
    reason: jax.Array
    event_xy: jax.Array
    event_time: jax.Array
    clearance: jax.Array


def reset(env: Env, key: jax.Array) -> EnvState:
    """The car on the start line, rolling at ``config.start_speed``; randomisation drawn from ``key``.

    The car's MuJoCo state is :func:`sim.plant.start_state`, constants computed once
    per scene and start, so a loop that starts episodes compiles no ``mjx.forward``."""
    pose = jnp.asarray(env.start_pose, jnp.float32)
    params = randomize.sample_params(env.config.randomization, key)
    ps = plant_lib.start_state(env.plant, env.start_pose, env.config.start_speed)
    return EnvState(
        plant=ps, params=params, laps=events.lap_init(env.geom, pose[:2], env.config.laps),
        step=jnp.zeros((), jnp.int32), done=jnp.zeros((), bool), reason=jnp.int32(events.RUNNING),
        event_xy=jnp.full((2,), jnp.nan, jnp.float32), event_time=jnp.float32(jnp.nan),
        clearance=jnp.float32(jnp.inf))


def true_state(env: Env, state: EnvState) -> jax.Array:
    """Ground-truth ``(x, y, theta, v)`` of the car."""
    return plant_lib.observe(env.plant, state.plant).astype(jnp.float32)


def observe(env: Env, state: EnvState, key: jax.Array) -> jax.Array:
    """The planner's observation ``(x, y, theta, v)`` with the configured noise."""
    obs = true_state(env, state)
    if any(env.config.obs_noise):
        obs = obs + jax.random.normal(key, (4,)) * jnp.asarray(env.config.obs_noise, jnp.float32)
    return obs


def step(env: Env, state: EnvState, u) -> EnvState:
    """One control period with ``u (2,)``; a finished episode is returned unchanged."""
    new_plant = plant_lib.step(env.plant, state.plant, jnp.asarray(u, jnp.float32), state.params)
    t_index = state.step + 1
    t = t_index.astype(jnp.float32) * env.control_dt
    obs = plant_lib.observe(env.plant, new_plant).astype(jnp.float32)
    clearance, worst_xy = events.outline_clearance(env.geom, plant_lib.outline(env.plant, new_plant))
    healthy = plant_lib.healthy(env.plant, new_plant) & jnp.isfinite(clearance)
    # A diverged step's position (NaN, or kilometres away) projects anywhere on the centre
    # line: the lap count and distance stay those of the state it left.
    laps = jax.tree_util.tree_map(lambda new, old: jnp.where(healthy, new, old),
                                  events.lap_update(env.geom, env.track_length, state.laps, obs[:2], t), state.laps)
    reason = jnp.select(
        [~healthy, clearance < 0, laps.best - laps.distance > env.config.wrong_way_distance,
         laps.laps >= env.config.laps, t_index >= env.max_steps],
        [events.UNSTABLE, events.OFF_TRACK, events.WRONG_WAY, events.LAPS_COMPLETED, events.TIME_LIMIT],
        events.RUNNING).astype(jnp.int32)
    ended = reason != events.RUNNING
    bad = (reason == events.OFF_TRACK) | (reason == events.UNSTABLE) | (reason == events.WRONG_WAY)
    new = EnvState(
        plant=new_plant, params=state.params, laps=laps, step=t_index, done=ended, reason=reason,
        event_xy=jnp.where(bad, jnp.select([reason == events.OFF_TRACK, reason == events.UNSTABLE],
                                           [worst_xy, true_state(env, state)[:2]], obs[:2]), state.event_xy),
        event_time=jnp.where(ended, t, state.event_time),
        clearance=jnp.minimum(state.clearance, jnp.where(healthy, clearance, -jnp.inf)))
    return jax.tree_util.tree_map(lambda a, b: jnp.where(state.done, a, b), state, new)


def reason_names(codes) -> list[str]:
    return [events.REASONS[int(c)] for c in np.asarray(codes).ravel()]
