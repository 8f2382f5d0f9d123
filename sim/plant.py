"""The MJX plant: the RC car of ``models/rc_car.xml``, stepped one control period at a time.

The planner's kinematic bicycle has state ``(x, y, theta)`` of the rear-axle centre and
control ``u = (V, delta)``; this module runs the same car as a MuJoCo rigid body with
Ackermann steering and four driven tyres, so the mismatch between the two can be
measured.

* ``load_plant(config, xml)`` compiles the MJCF once (host ``MjModel`` plus
  ``mjx.Model``), finds the joints and actuators by name, checks the geometry and
  settles the car on the ground in C MuJoCo to record its resting pose.
* ``reset(plant, pose, speed)`` and ``step(plant, state, u, params)`` are pure functions
  over a ``PlantState`` pytree: the ``mjx.Data`` plus the lagged speed command, the one
  piece of state the randomised speed lag needs that ``mjx.Data`` does not hold. They
  jit and vmap (a batch of cars is ``vmap(step, in_axes=(None, 0, 0))``, a batch of
  randomised cars ``vmap(step, in_axes=(None, 0, 0, 0))``).
* ``observe`` gives the planner state plus forward speed, ``footprint`` the chassis
  rectangle for failure checks, ``healthy`` a flag that the simulation is sane.

A ``Plant`` is itself a pytree whose only leaf is the ``mjx.Model``; the host model
(compared by its saved bytes, so two loads of one scene compile once), config, indices
and geometry are static metadata. Both ways of jitting work:

* ``jax.jit(step)(plant, state, u)`` (recommended): the model arrays are traced inputs,
  compiled once per plant (the static part keys the cache). On CPU this compiled
  faster and ran about 1.6x faster than the alternative for 64 cars;
* ``jax.jit(functools.partial(step, plant))``: the model is baked in as constants.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import importlib.util
import io
import math
import sys
from typing import Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# MJX prints "Failed to import warp" to stdout when the optional Warp backend is absent.
# That is expected (the JAX implementation is the default): drop those lines, pass any
# other output on to stderr, and keep stdout clean for --json output.
with contextlib.redirect_stdout(io.StringIO()) as _import_output:
    from mujoco import mjx
for _line in _import_output.getvalue().splitlines():
    if not _line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
        print(_line, file=sys.stderr)

from dualguard import placement
from models import model_path

IMPLS = ("jax", "warp")

CAR_BODY = "car"
ROOT_JOINT = "root"
CHASSIS_GEOM = "chassis"
STEER_JOINTS = ("steer_fl", "steer_fr")
STEER_ACTUATORS = ("steer_fl", "steer_fr")
WHEEL_JOINTS = ("wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")
DRIVE_ACTUATORS = ("drive_fl", "drive_fr", "drive_rl", "drive_rr")
TYRE_GEOMS = ("tyre_fl", "tyre_fr", "tyre_rl", "tyre_rr")
FRONT_BODIES = ("knuckle_fl", "knuckle_fr")
REAR_BODIES = ("wheel_rl", "wheel_rr")

_SETTLE_TIME = 1.0  # s of C MuJoCo at rest before reading the resting pose
_TOL = 1e-9


@dataclasses.dataclass(frozen=True)
class PlantConfig:
    """Static plant settings.

    Attributes:
        control_dt: control period (s); each ``step`` holds ``u`` this long.
        physics_dt: physics timestep (s); ``None`` keeps the model's ``<option
            timestep>``. ``control_dt`` must be an integer multiple of it.
        impl: MJX implementation passed to ``mjx.put_model``, one of ``IMPLS``.
        speed_min, speed_max: admissible speed command ``V`` (m/s); ``step`` clamps.
        steer_max: admissible bicycle-equivalent steering angle ``|delta|`` (rad).
    """

    control_dt: float = 0.02
    physics_dt: Optional[float] = None
    impl: str = "jax"
    speed_min: float = 0.7
    speed_max: float = 1.4
    steer_max: float = math.radians(25.0)

    def __post_init__(self):
        if self.impl not in IMPLS:
            raise ValueError(f"unknown MJX impl {self.impl!r}; valid: {', '.join(IMPLS)}")
        if self.impl == "warp" and importlib.util.find_spec("warp") is None:
            raise ValueError("MJX impl 'warp' needs the warp-lang package (pip install warp-lang)")
        _check_positive("control_dt", self.control_dt)
        if self.physics_dt is not None:
            _check_positive("physics_dt", self.physics_dt)
            substeps(self.control_dt, self.physics_dt)
        if not (math.isfinite(self.speed_min) and math.isfinite(self.speed_max)
                and self.speed_min <= self.speed_max):
            raise ValueError(
                f"need finite speed_min <= speed_max, got [{self.speed_min!r}, {self.speed_max!r}]")
        if not (0.0 < self.steer_max < math.pi / 2):
            raise ValueError(f"steer_max must lie in (0, pi/2) rad, got {self.steer_max!r}")


def substeps(control_dt: float, physics_dt: float) -> int:
    """Number of physics steps per control period; raises ``ValueError`` unless integer."""
    ratio = control_dt / physics_dt
    n = round(ratio)
    if n < 1 or abs(ratio - n) > 1e-6 * max(1.0, ratio):
        raise ValueError(
            f"control_dt={control_dt!r} is not an integer multiple of physics_dt={physics_dt!r}"
            f" (ratio {ratio:.6g})")
    return n


@dataclasses.dataclass(frozen=True)
class PlantIds:
    """Static indices into the model (all plain ints or tuples of ints)."""

    car_body: int
    car_bodies: tuple[int, ...]  # the car's subtree, for mass scaling
    car_dofs: tuple[int, ...]
    root_qpos: int  # free joint: qpos[root_qpos : root_qpos + 7] = (pos, quat)
    root_dof: int  # free joint: qvel[root_dof : root_dof + 6] = (world lin, local ang)
    steer_qpos: tuple[int, int]
    wheel_dof: tuple[int, int, int, int]
    steer_act: tuple[int, int]
    drive_act: tuple[int, int, int, int]


@dataclasses.dataclass(frozen=True)
class CarGeometry:
    """Car dimensions read from the model (m) and the resting pose.

    Attributes:
        wheelbase: rear-axle to front-axle distance ``L``.
        track: left-to-right wheel centre distance ``w``.
        wheel_radius: tyre radius ``r``.
        chassis: chassis rectangle ``(x_min, x_max, y_min, y_max)`` in the body frame.
        wheel_centers: ``(x, y)`` of the fl, fr, rl, rr wheel centres in the body frame
            (the front ones on their steering axes).
        wheel_half_width: half the width of a wheel (its visual cylinder; the tyre radius
            where a wheel has none), for the car's outline.
        steer_limit: the steering joints' mechanical limit (rad).
        rest_qpos: ``(nq,)`` settled qpos of a car at the origin, heading 0.
    """

    wheelbase: float
    track: float
    wheel_radius: float
    chassis: tuple[float, float, float, float]
    steer_limit: float
    rest_qpos: tuple[float, ...]
    wheel_centers: tuple[tuple[float, float], ...]
    wheel_half_width: float


class HostModel:
    """A host ``MjModel`` as static pytree metadata, keyed by what it compiles to.

    Two of them are equal when the models' saved bytes (``mj_saveModel``) are, so
    loading the same scene twice gives plants that share ``jax.jit``'s cache instead of
    compiling every loop again (an ``MjModel`` itself compares by identity). The digest
    is taken once, here: a model changed afterwards keeps its old key, as its
    ``mjx.Model``, put at the same time, keeps the old arrays.
    """

    __slots__ = ("model", "digest")

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        saved = np.empty(mujoco.mj_sizeModel(model), np.uint8)
        mujoco.mj_saveModel(model, None, saved)
        self.digest = hashlib.sha256(saved.tobytes()).hexdigest()

    def __eq__(self, other) -> bool:
        return isinstance(other, HostModel) and other.digest == self.digest

    def __hash__(self) -> int:
        return hash(self.digest)

    def __repr__(self) -> str:
        return f"HostModel({self.digest[:16]})"


@dataclasses.dataclass(frozen=True, eq=False)
class Plant:
    """A compiled car: host model, ``mjx.Model`` (the only pytree leaf) and statics."""

    host: HostModel
    mjx_model: mjx.Model
    config: PlantConfig
    ids: PlantIds
    geometry: CarGeometry

    @property
    def mj_model(self) -> mujoco.MjModel:
        return self.host.model

    @property
    def n_substeps(self) -> int:
        return substeps(self.config.control_dt, self.config.physics_dt)


jax.tree_util.register_dataclass(
    Plant, data_fields=["mjx_model"], meta_fields=["host", "config", "ids", "geometry"])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlantState:
    """What evolves: the MJX data and the lagged speed command.

    Attributes:
        data: ``mjx.Data`` of the scene.
        speed_cmd: ``()`` speed command after the first-order lag (m/s); equals the
            clamped command when no lag is randomised.
    """

    data: mjx.Data
    speed_cmd: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlantParams:
    """Domain-randomisation parameters, all ``()`` arrays; see ``sim.randomize``.

    Attributes:
        friction_scale: multiplies the sliding friction of every geom (tyres and ground).
        mass_scale: multiplies mass and inertia of every car body.
        gain_scale: multiplies the drive actuators' velocity gain.
        lag_tau: time constant (s) of a first-order lag on the speed command; 0 = none.
    """

    friction_scale: jax.Array
    mass_scale: jax.Array
    gain_scale: jax.Array
    lag_tau: jax.Array


def _check_positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def _id(m: mujoco.MjModel, obj: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(m, obj, name)
    if i < 0:
        raise ValueError(f"model has no {obj.name[6:].lower()} named {name!r}")
    return i


def _find_ids(m: mujoco.MjModel) -> PlantIds:
    car = _id(m, mujoco.mjtObj.mjOBJ_BODY, CAR_BODY)
    root = _id(m, mujoco.mjtObj.mjOBJ_JOINT, ROOT_JOINT)
    if m.jnt_type[root] != mujoco.mjtJoint.mjJNT_FREE or m.jnt_bodyid[root] != car:
        raise ValueError(f"joint {ROOT_JOINT!r} must be a free joint of body {CAR_BODY!r}")
    bodies = tuple(b for b in range(m.nbody) if _is_in_subtree(m, b, car))
    dofs = tuple(int(j) for j in range(m.nv) if m.dof_bodyid[j] in bodies)
    steer = [_id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in STEER_JOINTS]
    wheel = [_id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in WHEEL_JOINTS]
    steer_act = [_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in STEER_ACTUATORS]
    drive_act = [_id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in DRIVE_ACTUATORS]
    for a, j in zip(steer_act + drive_act, steer + wheel):
        if m.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or m.actuator_trnid[a, 0] != j:
            raise ValueError(f"actuator {m.actuator(a).name!r} must drive joint {m.joint(j).name!r}")
    return PlantIds(
        car_body=car,
        car_bodies=bodies,
        car_dofs=dofs,
        root_qpos=int(m.jnt_qposadr[root]),
        root_dof=int(m.jnt_dofadr[root]),
        steer_qpos=tuple(int(m.jnt_qposadr[j]) for j in steer),
        wheel_dof=tuple(int(m.jnt_dofadr[j]) for j in wheel),
        steer_act=tuple(steer_act),
        drive_act=tuple(drive_act),
    )


def _is_in_subtree(m: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(m.body_parentid[body])
    return body == root


def _measure_geometry(m: mujoco.MjModel, ids: PlantIds, config: PlantConfig) -> CarGeometry:
    """Reads the car's dimensions from the model and checks them against ``config``."""
    car = ids.car_body
    front = [m.body_pos[_id(m, mujoco.mjtObj.mjOBJ_BODY, n)] for n in FRONT_BODIES]
    rear = [m.body_pos[_id(m, mujoco.mjtObj.mjOBJ_BODY, n)] for n in REAR_BODIES]
    for n in FRONT_BODIES + REAR_BODIES:
        if m.body_parentid[_id(m, mujoco.mjtObj.mjOBJ_BODY, n)] != car:
            raise ValueError(f"body {n!r} must be a child of {CAR_BODY!r}")
    if abs(rear[0][0]) > 1e-6 or abs(rear[0][1] + rear[1][1]) > 1e-6:
        raise ValueError("the car body's origin must be the rear-axle centre")
    wheelbase = float(front[0][0] - rear[0][0])
    track = float(front[0][1] - front[1][1])
    radii = {float(m.geom_size[_id(m, mujoco.mjtObj.mjOBJ_GEOM, n), 0]) for n in TYRE_GEOMS}
    if len(radii) != 1:
        raise ValueError(f"all tyres must have one radius, got {sorted(radii)}")
    chassis = _id(m, mujoco.mjtObj.mjOBJ_GEOM, CHASSIS_GEOM)
    if m.geom_bodyid[chassis] != car or m.geom_type[chassis] != mujoco.mjtGeom.mjGEOM_BOX:
        raise ValueError(f"geom {CHASSIS_GEOM!r} must be a box of body {CAR_BODY!r}")
    cx, cy = m.geom_pos[chassis, :2]
    sx, sy = m.geom_size[chassis, :2]
    if not all(m.actuator_ctrllimited[a] for a in ids.steer_act):
        raise ValueError("steering actuators must be ctrl-limited (inheritrange from the joints)")
    steer_limit = float(min(min(-lo, hi) for lo, hi in (m.actuator_ctrlrange[a] for a in ids.steer_act)))
    inner = math.atan2(wheelbase * math.tan(config.steer_max),
                       wheelbase - 0.5 * track * math.tan(config.steer_max))
    if inner > steer_limit + _TOL:
        raise ValueError(
            f"steer_max={math.degrees(config.steer_max):.2f} deg needs an inner wheel angle of"
            f" {math.degrees(inner):.2f} deg, beyond the steering range"
            f" {math.degrees(steer_limit):.2f} deg")
    radius = radii.pop()
    wheel_bodies = [int(m.geom_bodyid[_id(m, mujoco.mjtObj.mjOBJ_GEOM, n)]) for n in TYRE_GEOMS]
    widths = [float(m.geom_size[g, 1]) for g in range(m.ngeom)
              if m.geom_bodyid[g] in wheel_bodies and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER]
    return CarGeometry(
        wheelbase=wheelbase,
        track=track,
        wheel_radius=radius,
        chassis=(float(cx - sx), float(cx + sx), float(cy - sy), float(cy + sy)),
        steer_limit=steer_limit,
        rest_qpos=_rest_qpos(m, ids),
        wheel_centers=tuple((float(p[0]), float(p[1])) for p in front + rear),
        wheel_half_width=max(widths) if widths else radius,
    )


def _rest_qpos(m: mujoco.MjModel, ids: PlantIds) -> tuple[float, ...]:
    """Settles the car at the origin in C MuJoCo; returns the resting qpos, heading 0."""
    d = mujoco.MjData(m)
    q = ids.root_qpos
    d.qpos[q:q + 7] = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    for _ in range(int(round(_SETTLE_TIME / m.opt.timestep))):
        mujoco.mj_step(m, d)
    if not np.isfinite(d.qpos).all():
        raise ValueError("the car does not come to rest on the ground (simulation unstable)")
    qpos = d.qpos.copy()
    w, x, y, z = qpos[q + 3:q + 7]
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    qpos[q + 3:q + 7] = _np_quat_mul((math.cos(yaw / 2), 0.0, 0.0, -math.sin(yaw / 2)),
                                     qpos[q + 3:q + 7])
    qpos[q:q + 2] = 0.0
    for name in STEER_JOINTS + WHEEL_JOINTS:
        qpos[m.jnt_qposadr[_id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]] = 0.0
    return tuple(float(v) for v in qpos)


def _np_quat_mul(a, b) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def load_plant(config: PlantConfig = PlantConfig(), xml: str | None = None) -> Plant:
    """Compiles the car (or a scene holding it) for MJX.

    Args:
        config: static settings; ``physics_dt=None`` takes the model's timestep.
        xml: MJCF text (e.g. from ``sim.scene.scene_xml``); ``None`` loads
            ``models/rc_car.xml``.

    Returns:
        a ``Plant`` whose ``config.physics_dt`` is always set.

    Raises:
        ValueError: if ``control_dt`` is not a multiple of the physics timestep, the
            model lacks the named car parts, or the steering range is too small.
    """
    if xml is None:
        m = mujoco.MjModel.from_xml_path(str(model_path("rc_car.xml")))
    else:
        m = mujoco.MjModel.from_xml_string(xml)
    if config.physics_dt is None:
        config = dataclasses.replace(config, physics_dt=float(m.opt.timestep))
    m.opt.timestep = config.physics_dt
    substeps(config.control_dt, config.physics_dt)
    ids = _find_ids(m)
    geometry = _measure_geometry(m, ids, config)
    # On JAX's default device: MJX's own default, the first device of the job, is another
    # process's in a multi-process job.
    model = mjx.put_model(m, device=placement.default_device(), impl=config.impl)
    return Plant(host=HostModel(m), mjx_model=model, config=config, ids=ids, geometry=geometry)


def ackermann(plant: Plant, delta: jax.Array) -> jax.Array:
    """Left and right wheel angles ``(2,)`` for bicycle-equivalent angle ``delta`` (rad).

    ``tan(delta_l) = L tan(delta) / (L - w/2 tan(delta))``, and ``+ w/2`` for the right
    wheel; both are clamped to the steering range.
    """
    g = plant.geometry
    t = jnp.tan(delta)
    half = 0.5 * g.track
    angles = jnp.arctan2(g.wheelbase * t, g.wheelbase - jnp.array([half, -half]) * t)
    return jnp.clip(angles, -g.steer_limit, g.steer_limit)


def actuation(plant: Plant, speed: jax.Array, delta: jax.Array) -> jax.Array:
    """Actuator controls ``(nu,)`` for rear-axle speed ``speed`` and steering ``delta``.

    Steering targets follow ``ackermann``; each tyre's spin target is its rolling
    speed on the kinematic turning circle over the radius (an electronic differential),
    so no tyre scrubs in a steady turn. Inputs are not clamped here (``step`` does).
    """
    g = plant.geometry
    ids = plant.ids
    angles = ackermann(plant, delta)
    yaw_rate = speed * jnp.tan(delta) / g.wheelbase
    rear = speed + jnp.array([-0.5, 0.5]) * g.track * yaw_rate
    front = rear / jnp.cos(angles)
    omega = jnp.concatenate([front, rear]) / g.wheel_radius
    ctrl = jnp.zeros(plant.mj_model.nu, dtype=omega.dtype)
    return ctrl.at[jnp.array(ids.steer_act)].set(angles).at[jnp.array(ids.drive_act)].set(omega)


def clamp_control(plant: Plant, u: jax.Array) -> jax.Array:
    """Clamps ``u (2,) = (V, delta)`` to the config's limits."""
    c = plant.config
    u = jnp.asarray(u)
    return jnp.stack([jnp.clip(u[0], c.speed_min, c.speed_max),
                      jnp.clip(u[1], -c.steer_max, c.steer_max)])


def apply_params(plant: Plant, params: PlantParams) -> mjx.Model:
    """The plant's ``mjx.Model`` with randomisation ``params`` applied (pure).

    Scaling all car masses and inertias by ``s`` scales the car's inverse inertia by
    about ``1/s`` (exactly, but for the unscaled motor armature), so
    ``body_invweight0``/``dof_invweight0``, which set constraint softness, are divided
    by ``s`` too. Friction scales every geom, so MuJoCo's max-combination of the tyre
    and ground coefficients scales with it.
    """
    m = plant.mjx_model
    ids = plant.ids
    bodies = jnp.array(ids.car_bodies)
    dofs = jnp.array(ids.car_dofs)
    drive = jnp.array(ids.drive_act)
    s = params.mass_scale
    return m.replace(
        geom_friction=m.geom_friction.at[:, 0].multiply(params.friction_scale),
        body_mass=m.body_mass.at[bodies].multiply(s),
        body_subtreemass=m.body_subtreemass.at[bodies].multiply(s),
        body_inertia=m.body_inertia.at[bodies].multiply(s),
        body_invweight0=m.body_invweight0.at[bodies].divide(s),
        dof_invweight0=m.dof_invweight0.at[dofs].divide(s),
        actuator_gainprm=m.actuator_gainprm.at[drive, 0].multiply(params.gain_scale),
        actuator_biasprm=m.actuator_biasprm.at[drive, 2].multiply(params.gain_scale),
    )


def _lag(plant: Plant, previous: jax.Array, target: jax.Array, tau: jax.Array) -> jax.Array:
    """Exact zero-order-hold update of ``dv/dt = (target - v) / tau``; ``tau = 0``: no lag."""
    alpha = -jnp.expm1(-plant.config.control_dt / jnp.where(tau > 0, tau, 1.0))
    return jnp.where(tau > 0, previous + alpha * (target - previous), target)


def reset(plant: Plant, pose: jax.Array, speed: jax.Array | float = 0.0) -> PlantState:
    """A car resting on the ground at ``pose``, rolling straight at ``speed``.

    Args:
        plant: from ``load_plant``.
        pose: ``(3,)`` rear-axle centre ``(x, y, theta)`` (m, m, rad).
        speed: forward speed (m/s); the tyres spin at ``speed / r``, steering straight.

    Returns:
        ``PlantState`` after ``mjx.forward`` (derived fields and contacts are valid,
        and the solver is warm-started with the resting accelerations).
    """
    pose = jnp.asarray(pose, dtype=float)
    speed = jnp.asarray(speed, dtype=pose.dtype)
    qpos, qvel, ctrl = _start_coordinates(plant, pose, speed)
    data = mjx.make_data(plant.mj_model, impl=plant.config.impl).replace(qpos=qpos, qvel=qvel, ctrl=ctrl)
    data = mjx.forward(plant.mjx_model, data)
    return PlantState(data=data.replace(qacc_warmstart=data.qacc), speed_cmd=speed)


def _start_coordinates(plant: Plant, pose: jax.Array, speed: jax.Array):
    """``(qpos, qvel, ctrl)`` of :func:`reset`: the resting pose moved to ``pose (3,)``,
    rolling straight at ``speed``."""
    ids = plant.ids
    g = plant.geometry
    x, y, theta = pose[0], pose[1], pose[2]
    q, v = ids.root_qpos, ids.root_dof
    rest = jnp.asarray(np.array(g.rest_qpos), dtype=pose.dtype)
    yaw = jnp.stack([jnp.cos(theta / 2), 0.0 * theta, 0.0 * theta, jnp.sin(theta / 2)])
    qpos = rest.at[q:q + 2].set(jnp.stack([x, y])).at[q + 3:q + 7].set(
        _quat_mul(yaw, rest[q + 3:q + 7]))
    qvel = jnp.zeros(plant.mj_model.nv, dtype=pose.dtype)
    qvel = qvel.at[v:v + 3].set(speed * jnp.stack([jnp.cos(theta), jnp.sin(theta), 0.0 * theta]))
    qvel = qvel.at[jnp.array(ids.wheel_dof)].set(speed / g.wheel_radius)
    return qpos, qvel, actuation(plant, speed, 0.0 * speed)


def start_state(plant: Plant, pose: tuple[float, float, float], speed: float) -> PlantState:
    """:func:`reset` at a fixed ``pose`` and ``speed``, as constants: the derived fields
    come from C MuJoCo's ``mj_forward`` of the same model, computed once per scene, pose
    and speed.

    A loop traced with it (an episode's start, ``sim.env.reset``) compiles no
    ``mjx.forward``: on the 2-core CPU, 4 cars' start and 50 control steps compiled in
    15-17 s instead of 24-25 (and traced in 3.4 s instead of 5.4-6.4). Positions,
    velocities and controls are :func:`reset`'s; the derived fields agree with MJX's to
    float32 rounding, the constraint solve (its accelerations, the warm start of the
    first step) to the solvers' tolerance.

    Args:
        plant: from ``load_plant`` (inside a trace its ``mjx_model`` may be a tracer:
            the state comes from the host model, which the ``mjx.Model`` was put from).
        pose: ``(x, y, theta)`` as Python numbers (m, m, rad).
        speed: forward speed (m/s).
    """
    leaves, treedef = _start_leaves(plant.host, plant.config, plant.ids, plant.geometry,
                                    tuple(float(v) for v in pose), float(speed),
                                    jax.dtypes.canonicalize_dtype(float).name)
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(leaf) for leaf in leaves])


@functools.lru_cache(maxsize=64)
def _start_leaves(host: HostModel, config: PlantConfig, ids: PlantIds, geometry: CarGeometry,
                  pose: tuple[float, float, float], speed: float, dtype: str):
    # Called while a loop is traced: the coordinates' (small) program is compiled as
    # usual and run eagerly (ensure_compile_time_eval), so no operation joins the trace.
    # ``dtype`` is reset's (float32, or float64 under jax_enable_x64).
    plant = Plant(host=host, mjx_model=None, config=config, ids=ids, geometry=geometry)
    with jax.ensure_compile_time_eval():
        args = (jnp.asarray(np.array(pose), dtype), jnp.asarray(speed, dtype))
    coordinates = jax.jit(functools.partial(_start_coordinates, plant)).lower(*args).compile()
    with jax.ensure_compile_time_eval():
        qpos, qvel, ctrl = (np.asarray(a, np.float64) for a in coordinates(*args))
        m = host.model
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:], d.ctrl[:] = qpos, qvel, ctrl
        mujoco.mj_forward(m, d)
        d.qacc_warmstart[:] = d.qacc
        data = mjx.put_data(m, d, device=placement.default_device(), impl=config.impl)
        state = PlantState(data=data, speed_cmd=args[1])
        leaves, treedef = jax.tree_util.tree_flatten(state)
        return [np.asarray(leaf) for leaf in leaves], treedef


def step(plant: Plant, state: PlantState, u: jax.Array,
         params: PlantParams | None = None) -> PlantState:
    """Holds ``u`` for one control period (``plant.n_substeps`` physics steps).

    Args:
        plant: from ``load_plant``.
        state: current ``PlantState``.
        u: ``(2,)`` command ``(V, delta)`` (m/s, rad), clamped to the config's limits.
        params: optional ``PlantParams``; ``None`` runs the nominal model (same result
            as ``sim.randomize.nominal_params()``).

    Returns:
        the ``PlantState`` one ``control_dt`` later.
    """
    u = clamp_control(plant, u)
    if params is None:
        model, speed = plant.mjx_model, u[0]
    else:
        model = apply_params(plant, params)
        speed = _lag(plant, state.speed_cmd, u[0], params.lag_tau)
    data = state.data.replace(ctrl=actuation(plant, speed, u[1]))
    data = jax.lax.fori_loop(0, plant.n_substeps, lambda _, d: mjx.step(model, d), data)
    return PlantState(data=data, speed_cmd=speed)


def _quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    w1, x1, y1, z1 = a[0], a[1], a[2], a[3]
    w2, x2, y2, z2 = b[0], b[1], b[2], b[3]
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                      w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                      w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _quat_to_mat(quat: jax.Array) -> jax.Array:
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _root(plant: Plant, state: PlantState | mjx.Data) -> tuple[jax.Array, jax.Array, jax.Array]:
    data = state.data if isinstance(state, PlantState) else state
    q, v = plant.ids.root_qpos, plant.ids.root_dof
    quat = data.qpos[q + 3:q + 7]
    return data.qpos[q:q + 3], _quat_to_mat(quat / jnp.linalg.norm(quat)), data.qvel[v:v + 3]


def observe(plant: Plant, state: PlantState | mjx.Data) -> jax.Array:
    """Planner observation ``(4,) = (x, y, theta, v)``.

    ``(x, y)`` is the rear-axle centre (the car body's origin), ``theta`` the yaw of the
    body's x axis in ``(-pi, pi]``, ``v`` the body-frame forward velocity of the
    rear-axle centre (m/s). Read from ``qpos``/``qvel``, so valid right after ``step``.
    """
    pos, rot, vel = _root(plant, state)
    theta = jnp.arctan2(rot[1, 0], rot[0, 0])
    theta = jnp.where(theta <= -jnp.pi, theta + 2 * jnp.pi, theta)
    return jnp.stack([pos[0], pos[1], theta, rot[:, 0] @ vel])


def _chassis_corners(g: CarGeometry) -> jax.Array:
    """The chassis rectangle ``(4, 2)`` in the body frame, counter-clockwise from rear-right."""
    x0, x1, y0, y1 = g.chassis
    return jnp.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def _to_world(plant: Plant, state: PlantState | mjx.Data, body_xy: jax.Array) -> jax.Array:
    """Body-frame points ``(..., 2)`` at ground level, projected to world ``(x, y)``
    through the body's full 3-D orientation."""
    pos, rot, _ = _root(plant, state)
    points = jnp.concatenate([body_xy, jnp.zeros(body_xy.shape[:-1] + (1,))], -1)
    return (points @ rot.T + pos)[..., :2]


def footprint(plant: Plant, state: PlantState | mjx.Data) -> jax.Array:
    """Chassis rectangle corners ``(4, 2)`` in world ``(x, y)``, counter-clockwise.

    Order in the body frame: rear-right, front-right, front-left, rear-left, each
    projected from ground level through the body's full 3-D orientation.
    """
    return _to_world(plant, state, _chassis_corners(plant.geometry))


def outline(plant: Plant, state: PlantState | mjx.Data) -> jax.Array:
    """The car's outline ``(5, 4, 2)`` in world ``(x, y)``: the chassis rectangle of
    :func:`footprint`, then the fl, fr, rl, rr wheels (tyre radius by
    ``wheel_half_width``, the front ones turned to their steering joints' angles), each
    counter-clockwise and projected as the footprint is. The wheels stick out past the
    chassis: 2.5 mm going straight, 17 mm at full lock.
    """
    g = plant.geometry
    data = state.data if isinstance(state, PlantState) else state
    r, w = g.wheel_radius, g.wheel_half_width
    wheel = jnp.array([[-r, -w], [r, -w], [r, w], [-r, w]])
    angles = [data.qpos[i] for i in plant.ids.steer_qpos] + [0.0, 0.0]  # the rear wheels do not steer
    parts = [_chassis_corners(g)]
    for (cx, cy), a in zip(g.wheel_centers, angles):
        c, s = jnp.cos(a), jnp.sin(a)
        parts.append(jnp.stack([c * wheel[:, 0] - s * wheel[:, 1] + cx, s * wheel[:, 0] + c * wheel[:, 1] + cy], -1))
    return _to_world(plant, state, jnp.stack(parts))


# No RC car moves this fast (m/s): a body speed beyond it is a simulation that blew up.
MAX_HEALTHY_SPEED = 50.0


def healthy(plant: Plant, state: PlantState | mjx.Data) -> jax.Array:
    """``()`` bool: the state is finite, the car is upright (body z axis above 60 deg) and
    slower than :data:`MAX_HEALTHY_SPEED`.

    A flag for jitted loops; a randomised model pushed past its stable range (e.g. a
    tiny mass with a large gain) shows up here rather than as an exception, whether it
    diverges to NaN or to a finite but absurd state (1e11 m away after one step).
    """
    data = state.data if isinstance(state, PlantState) else state
    _, rot, vel = _root(plant, data)
    finite = jnp.isfinite(data.qpos).all() & jnp.isfinite(data.qvel).all()
    return finite & (rot[2, 2] > 0.5) & (jnp.sum(vel * vel) < MAX_HEALTHY_SPEED ** 2)
