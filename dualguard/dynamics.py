"""Vehicle models shared by the planner and the HJ solver.

Each model is a frozen dataclass that provides, in one place, everything both sides
need so they can never disagree:

* ``f(x, u, d)``: continuous dynamics, state ``x (nx,)``, control ``u (nu,)``,
  disturbance ``d (nd,)``;
* ``step(x, u, d, dt)``: one discrete step (Euler, or RK4 with ``integrator="rk4"``);
  on parts it also runs from the control's *drive* (what ``f`` reads of ``u``, such as
  the bicycle's ``(V, tan(delta))``), which the sample filter selects directly;
* ``worst_disturbance(x, grad)``: ``argmin_d grad . f(x, u, d)``;
* ``optimal_safe_control(x, grad)``: ``argmax_u min_d grad . f(x, u, d)`` in closed
  form, the paper's Eq. (9);
* ``hamiltonian(x, grad)``: ``max_u min_d grad . f``.

The math is written on *parts* (tuples of arrays, one per component) so the same
code runs per sample under ``vmap``/``scan`` and on ``(block,)`` vectors inside the
fused GPU rollout kernel; the array methods are thin wrappers.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import jax.numpy as jnp
import numpy as np

Parts = tuple  # tuple of arrays (or scalars), one per vector component

INTEGRATORS = ("euler", "rk4")


# tan(x) = x + x z P(z), z = x^2, on |x| <= pi/4: P of degree 6, fitted in float64 to the
# relative error at 4000 Chebyshev nodes (weighted least squares), rounded to float32. In
# float32 it is within 1 ulp of the correctly rounded tan there (sin(x) / cos(x): 2 ulp).
TAN_SERIES = (0.33333349227905273, 0.13332679867744446, 0.05405799299478531, 0.021292243152856827,
              0.010809898376464844, 0.00012191093264846131, 0.004360605962574482)
TAN_SERIES_MAX = math.pi / 4


def tan_series(x):
    """``tan(x)`` for ``|x| <= pi/4`` (any shape) from :data:`TAN_SERIES`: multiply-adds
    only, no range reduction and no branch (wrong outside that range)."""
    z = x * x
    p = TAN_SERIES[-1]
    for c in TAN_SERIES[-2::-1]:
        p = p * z + c
    return x + x * z * p


def wrap_angle(theta):
    """Wraps an angle (any shape) into ``[-pi, pi)``."""
    return theta - 2.0 * math.pi * jnp.floor((theta + math.pi) / (2.0 * math.pi))


def _check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def _check_interval(name: str, lo: float, hi: float) -> None:
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"{name} must satisfy finite lo <= hi, got [{lo!r}, {hi!r}]")


def is_integer(value) -> bool:
    """A Python or NumPy integer that is not a bool (to Python, ``True`` is the int 1)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def coerce_number_fields(obj, scalars: tuple[str, ...], vectors: dict[str, int] | None = None) -> None:
    """Stores each named field of a frozen dataclass ``obj`` as a float (``scalars``) or a
    tuple of ``n`` floats (``vectors``), so settings built from lists, ints or NumPy numbers
    stay hashable (a static jit argument) and fingerprint alike (``15`` and ``15.0`` are one
    setting); anything else raises a ValueError naming the field."""
    for name in scalars:
        value = getattr(obj, name)
        number = None if isinstance(value, (str, bytes)) else np.asarray(value)
        if number is None or number.ndim != 0 or number.dtype.kind not in "iuf":
            raise ValueError(f"{name} must be a number, got {value!r}")
        object.__setattr__(obj, name, float(number))
    for name, n in (vectors or {}).items():
        value = getattr(obj, name)
        try:
            items = tuple(float(v) for v in value)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be {n} numbers, got {value!r}") from None
        if len(items) != n:
            raise ValueError(f"{name} needs {n} entries, got {len(items)}: {value!r}")
        object.__setattr__(obj, name, items)


class _Model:
    """Array-level API shared by all models; subclasses implement the ``*_parts`` math."""

    nx: int
    nu: int
    nd: int
    integrator: str
    disturbance_max: tuple[float, ...]

    def _check_common(self) -> None:
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator {self.integrator!r}; valid: {', '.join(INTEGRATORS)}")
        for i, b in enumerate(self.disturbance_max):
            if not (math.isfinite(b) and b >= 0):
                raise ValueError(f"disturbance_max[{i}] must be finite and >= 0, got {b!r}")

    # --- bounds -------------------------------------------------------------------
    def control_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Returns ``(lo (nu,), hi (nu,))`` float32 arrays."""
        lo, hi = zip(*self.control_box())
        return np.asarray(lo, np.float32), np.asarray(hi, np.float32)

    def control_box(self) -> tuple[tuple[float, float], ...]:
        raise NotImplementedError

    # --- parts math (overridden) --------------------------------------------------
    def drive_parts(self, u: Parts) -> Parts:
        """What the dynamics read of a control ``u`` (``u`` itself unless a model says otherwise)."""
        return u

    def f_drive_parts(self, x: Parts, drive: Parts, d: Parts) -> Parts:
        """``f`` from the control's :meth:`drive_parts`."""
        raise NotImplementedError

    def boxed_drive_parts(self, u: Parts) -> Parts:
        """:meth:`drive_parts` of a control inside :meth:`control_box` (a sampled one),
        which a model may compute more cheaply (to float32 rounding)."""
        return self.drive_parts(u)

    def filtered_drive_parts(self, filtered, u_safe: Parts, u: Parts) -> Parts:
        """:meth:`boxed_drive_parts` of ``where(filtered, u_safe, u)``, ``u_safe`` from
        :meth:`safe_control_parts`. A model may compute it so that its transcendental
        functions read ``u`` alone, not the filter's outcome: inside the fused GPU kernel
        they can then run while the value lookup is in flight instead of after it."""
        return self.boxed_drive_parts(tuple(jnp.where(filtered, s, c) for s, c in zip(u_safe, u)))

    def f_parts(self, x: Parts, u: Parts, d: Parts) -> Parts:
        return self.f_drive_parts(x, self.drive_parts(u), d)

    def safe_control_parts(self, x: Parts, grad: Parts) -> Parts:
        raise NotImplementedError

    def worst_disturbance_parts(self, x: Parts, grad: Parts) -> Parts:
        """The disturbance box's minimiser of ``grad . d`` (disturbance enters additively in x, y)."""
        return tuple(-b * jnp.sign(grad[i]) for i, b in enumerate(self.disturbance_max))

    def step_parts(self, x: Parts, u: Parts, d: Parts, dt: float) -> Parts:
        """One discrete step with ``u`` and ``d`` held constant; theta wrapped to ``[-pi, pi)``."""
        return self.step_drive_parts(x, self.drive_parts(u), d, dt)

    def step_drive_parts(self, x: Parts, drive: Parts, d: Parts, dt: float) -> Parts:
        """:meth:`step_parts` from the control's :meth:`drive_parts`."""
        if self.integrator == "euler":
            dx = self.f_drive_parts(x, drive, d)
            nxt = tuple(xi + dt * dxi for xi, dxi in zip(x, dx))
        else:
            def shift(scale, k):
                return tuple(xi + scale * ki for xi, ki in zip(x, k))

            k1 = self.f_drive_parts(x, drive, d)
            k2 = self.f_drive_parts(shift(0.5 * dt, k1), drive, d)
            k3 = self.f_drive_parts(shift(0.5 * dt, k2), drive, d)
            k4 = self.f_drive_parts(shift(dt, k3), drive, d)
            nxt = tuple(
                xi + dt / 6.0 * (a + 2.0 * b + 2.0 * c + e) for xi, a, b, c, e in zip(x, k1, k2, k3, k4)
            )
        return nxt[:2] + (wrap_angle(nxt[2]),)

    # --- array wrappers -----------------------------------------------------------
    def f(self, x, u, d=None):
        """Continuous dynamics; ``x (nx,)``, ``u (nu,)``, ``d (nd,)`` or None for zero."""
        return jnp.stack(self.f_parts(_parts(x, self.nx), _parts(u, self.nu), self._d_parts(d)))

    def step(self, x, u, d=None, dt: float = 0.02):
        """Discrete step ``x (nx,) -> (nx,)``."""
        return jnp.stack(self.step_parts(_parts(x, self.nx), _parts(u, self.nu), self._d_parts(d), dt))

    def worst_disturbance(self, x, grad):
        """``argmin_d grad . f(x, u, d)`` for ``grad (nx,)``; shape ``(nd,)``."""
        return jnp.stack(self.worst_disturbance_parts(_parts(x, self.nx), _parts(grad, self.nx)))

    def optimal_safe_control(self, x, grad):
        """Eq. (9): ``argmax_u min_d grad . f(x, u, d)``; shape ``(nu,)``."""
        return jnp.stack(self.safe_control_parts(_parts(x, self.nx), _parts(grad, self.nx)))

    def hamiltonian(self, x, grad):
        """``max_u min_d grad . f(x, u, d)`` (scalar)."""
        xp, gp = _parts(x, self.nx), _parts(grad, self.nx)
        u = self.safe_control_parts(xp, gp)
        d = self.worst_disturbance_parts(xp, gp)
        return sum(g * fi for g, fi in zip(gp, self.f_parts(xp, u, d)))

    def max_partials(self, x):
        """Upper bounds ``(..., nx)`` on ``|f_i|`` over controls and disturbances at ``x``
        (the HJ solver's dissipation coefficients)."""
        theta = x[..., 2]
        v = self.max_forward_speed()
        return jnp.stack(
            [
                v * jnp.abs(jnp.cos(theta)) + self.disturbance_max[0],
                v * jnp.abs(jnp.sin(theta)) + self.disturbance_max[1],
                jnp.full_like(theta, self.max_turn_rate()),
            ],
            -1,
        )

    def max_forward_speed(self) -> float:
        """Largest commanded forward speed."""
        raise NotImplementedError

    def max_turn_rate(self) -> float:
        """Largest ``|theta_dot|`` over controls."""
        raise NotImplementedError

    def params(self) -> dict:
        """Every parameter, for fingerprints and result files."""
        out = {"model": type(self).__name__}
        out.update(dataclasses.asdict(self))
        return out

    def reach_params(self) -> dict:
        """The parameters an HJ solve reads (:meth:`params` without the planner's
        integrator, which the solve never uses), for BRT fingerprints: an RK4 planner
        reuses the Euler planner's BRT."""
        return {k: v for k, v in self.params().items() if k != "integrator"}

    def _d_parts(self, d) -> Parts:
        if d is None:
            return tuple(0.0 for _ in range(self.nd))
        return _parts(d, self.nd)


def _parts(v, n: int) -> Parts:
    if isinstance(v, tuple):
        return v
    return tuple(v[..., i] for i in range(n))


@dataclasses.dataclass(frozen=True)
class KinematicBicycle(_Model):
    """Kinematic bicycle, the paper's Eq. (12), reference point at the rear axle.

    ``x = (px, py, theta)``, ``u = (V, delta)``, ``d = (dx, dy)``::

        px_dot = V cos(theta) + dx,  py_dot = V sin(theta) + dy,  theta_dot = V tan(delta) / L
    """

    wheelbase: float = 0.235
    speed_range: tuple[float, float] = (0.7, 1.4)
    steer_range: tuple[float, float] = (-math.radians(25.0), math.radians(25.0))
    disturbance_max: tuple[float, float] = (0.1, 0.1)
    integrator: Literal["euler", "rk4"] = "euler"

    nx = 3
    nu = 2
    nd = 2

    def __post_init__(self):
        coerce_number_fields(self, ("wheelbase",), {"speed_range": 2, "steer_range": 2, "disturbance_max": self.nd})
        _check_positive("wheelbase", self.wheelbase)
        _check_interval("speed_range", *self.speed_range)
        _check_interval("steer_range", *self.steer_range)
        if self.speed_range[0] <= 0:
            raise ValueError(f"speed_range must be positive (forward driving), got {self.speed_range}")
        if max(abs(s) for s in self.steer_range) >= math.pi / 2:
            raise ValueError(f"steer_range must lie inside (-pi/2, pi/2), got {self.steer_range}")
        self._check_common()

    def control_box(self):
        return (tuple(self.speed_range), tuple(self.steer_range))

    def drive_parts(self, u):
        v, delta = u
        # sin / cos: XLA's CPU tan is not vectorised and costs twice as much.
        return (v, jnp.sin(delta) / jnp.cos(delta))

    def f_drive_parts(self, x, drive, d):
        theta = x[2]
        v, tan_delta = drive
        return (
            v * jnp.cos(theta) + d[0],
            v * jnp.sin(theta) + d[1],
            v * tan_delta / self.wheelbase,
        )

    def boxed_drive_parts(self, u):
        # Inside a steering range within +-pi/4 (the paper's is +-25 deg), a series with
        # no branch, where sin / cos branch to a slow path for large angles.
        if max(abs(s) for s in self.steer_range) > TAN_SERIES_MAX:
            return self.drive_parts(u)
        return (u[0], tan_series(u[1]))

    def steer_tangents(self) -> tuple[float, float]:
        """``tan`` of the steering range's ends ``(lo, hi)``, where ``u*_safe`` steers."""
        return math.tan(self.steer_range[0]), math.tan(self.steer_range[1])

    def filtered_drive_parts(self, filtered, u_safe, u):
        # u*_safe steers to an end of the range, whose tangent is a constant: the sample's
        # own tangent is then the only one computed, and it does not wait for the filter.
        v, tan_delta = self.boxed_drive_parts(u)
        tan_lo, tan_hi = self.steer_tangents()
        tan_safe = jnp.where(u_safe[1] >= self.steer_range[1], np.float32(tan_hi), np.float32(tan_lo))
        return (jnp.where(filtered, u_safe[0], v), jnp.where(filtered, tan_safe, tan_delta))

    def safe_control_parts(self, x, grad):
        # grad . f = V * (gx cos + gy sin + gth tan(delta) / L) + grad . d: tan is monotone,
        # so delta goes to the end matching sign(gth); then V to the end matching the sign
        # of the bracket.
        theta = x[2]
        gx, gy, gth = grad
        lo, hi = self.steer_range
        tan_lo, tan_hi = self.steer_tangents()
        delta = jnp.where(gth >= 0, hi, lo)
        turn = jnp.where(gth >= 0, gth * tan_hi, gth * tan_lo) / self.wheelbase
        bracket = gx * jnp.cos(theta) + gy * jnp.sin(theta) + turn
        v = jnp.where(bracket >= 0, self.speed_range[1], self.speed_range[0])
        return (v, delta)

    def max_forward_speed(self):
        return self.speed_range[1]

    def max_turn_rate(self):
        return self.speed_range[1] * max(abs(t) for t in self.steer_tangents()) / self.wheelbase


@dataclasses.dataclass(frozen=True)
class DubinsCar(_Model):
    """Dubins car, the paper's Eq. (11): constant speed, turn-rate control.

    ``x = (px, py, theta)``, ``u = (omega,)``, ``d = (dx, dy)``::

        px_dot = V cos(theta) + dx,  py_dot = V sin(theta) + dy,  theta_dot = omega
    """

    speed: float = 2.0
    turn_rate_max: float = 3.0
    disturbance_max: tuple[float, float] = (0.0, 0.0)
    integrator: Literal["euler", "rk4"] = "euler"

    nx = 3
    nu = 1
    nd = 2

    def __post_init__(self):
        coerce_number_fields(self, ("speed", "turn_rate_max"), {"disturbance_max": self.nd})
        _check_positive("speed", self.speed)
        _check_positive("turn_rate_max", self.turn_rate_max)
        self._check_common()

    def control_box(self):
        return ((-self.turn_rate_max, self.turn_rate_max),)

    def f_drive_parts(self, x, drive, d):
        theta = x[2]
        return (
            self.speed * jnp.cos(theta) + d[0],
            self.speed * jnp.sin(theta) + d[1],
            drive[0] + 0.0 * theta,
        )

    def safe_control_parts(self, x, grad):
        return (jnp.where(grad[2] >= 0, self.turn_rate_max, -self.turn_rate_max),)

    def max_forward_speed(self):
        return self.speed

    def max_turn_rate(self):
        return self.turn_rate_max


MODELS = {"bicycle": KinematicBicycle, "dubins": DubinsCar}


def model_from_params(params: dict) -> _Model:
    """Rebuilds a model from :meth:`params` output (e.g. read back from a value file)."""
    params = dict(params)
    name = params.pop("model", None)
    classes = {cls.__name__: cls for cls in MODELS.values()}
    if name not in classes:
        raise ValueError(f"unknown model {name!r}; valid: {', '.join(sorted(classes))}")
    fields = {f.name for f in dataclasses.fields(classes[name])}
    unknown = sorted(set(params) - fields)
    if unknown:
        raise ValueError(f"unknown {name} parameters {unknown}; valid: {', '.join(sorted(fields))}")
    return classes[name](**params)
