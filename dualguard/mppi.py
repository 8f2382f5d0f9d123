"""MPPI with HJ safety filtering (the paper's Algorithm 1), pure functional.

One planner covers all six controllers through three switches (see
:mod:`dualguard.controllers`): the cost source (``none`` / ``obs`` / ``brt`` /
``shield``), the least-restrictive filter on every sampled step, and the filter on the
executed control.

API::

    state = init(config, key)
    state, u, info = plan(config, state, x, guard, task)

``config`` is static (hashable); ``state``, ``x``, ``guard`` (a
:class:`~dualguard.grid.ValueGrid`) and ``task`` are pytrees, so ``plan`` jits and
``vmap``s over cars. Sample rollouts run either as a ``lax.scan`` over the horizon
(CPU) or as one fused Pallas kernel (GPU); both compute the same function.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import math
import warnings
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from dualguard import native
from dualguard.dynamics import DubinsCar, KinematicBicycle, coerce_number_fields, is_integer
from dualguard.filters import least_restrictive, shield_repair
from dualguard.grid import ValueGrid

COST_SOURCES = ("none", "obs", "brt", "shield")
BACKENDS = ("auto", "scan", "pallas", "pallas_interpret")
BATCH_CARS_FOR_WARPS = 1024
"""Batched planners per device from which the sample filter's kernel runs one thread
per sample (:meth:`MPPIConfig.for_batch`)."""


@dataclasses.dataclass(frozen=True)
class MPPIConfig:
    """Static planner settings (hashable; pass as a static argument).

    Attributes:
        model: the rollout model (also the model the BRT was solved for).
        samples: ``K``, sampled control sequences per step.
        horizon: ``H``, steps per rollout.
        dt: rollout step in seconds.
        temperature: ``lambda`` of the softmax weights.
        noise_std: ``(nu,)`` standard deviation of the Gaussian perturbations.
        cost_source: safety term in the sample cost: ``none``, ``obs`` (penalty where the
            task's failure margin is <= 0), ``brt`` (penalty where V <= 0) or ``shield``
            (discrete CBF cost ``max(0, (1 - gamma) V(x_t) - V(x_{t+1}))``).
        filter_samples: apply the least-restrictive filter at every sampled step.
        filter_output: apply the least-restrictive filter to the executed control.
        filter_threshold: the filter acts where ``V(x) <= filter_threshold``.
        penalty: cost per step for ``obs`` / ``brt`` violations.
        shield_gamma: CBF decay rate ``gamma`` in (0, 1].
        shield_weight: weight of the CBF cost.
        repair_steps: Shield-MPPI repair: gradient steps on the executed control.
        repair_rate: repair step length as a fraction of each control's range.
        initial_control: ``(nu,)`` warm-start control (default: the box centre).
        backend: rollout implementation: ``auto`` (Pallas on GPU where JAX has Pallas's
            Triton backend, scan elsewhere), ``scan``, ``pallas`` or ``pallas_interpret``
            (the kernel on CPU, for tests).
        block: samples per Pallas program, a power of two, or None for the default:
            16 with the sample filter, 32 without. A program of up to 32 samples runs as
            one warp. At 16 two threads share each sample, and the value lookup that a
            filtered step waits on loads half of each corner's four channels on each of
            them. Without that lookup the second thread only repeats the first one's
            work. Programs of one warp spread over more multiprocessors, and at K = 1000
            the GPU has multiprocessors to spare (docs/benchmarks.md, "Samples per
            program" and "a corner's channels as one row"). A batch of many planners
            has none to spare: :meth:`for_batch` gives the default 32 there.
        lookup_kernel: how the scan rollout reads the value grid on a CPU, in the
            sample filter and in the BRT and Shield costs: ``auto`` (the compiled
            kernels of :mod:`dualguard.native` where JAX's default backend is the CPU,
            the kernels serve the guard (and, for the filter, the model) and could be
            built; XLA's lookup otherwise), ``xla``, or ``native`` (the kernels wherever
            the plan runs on a CPU, or an error saying why they cannot). GPUs and the
            Pallas kernel always use their own lookup.
        record: keep every sample's trajectory and per-step filter flags in the plan
            info (for viewers and tests); off in long batched runs, where they would
            only cost memory and bandwidth (``K x H`` per car and step).
        name: controller name, for reports.
    """

    model: KinematicBicycle | DubinsCar
    samples: int = 1000
    horizon: int = 100
    dt: float = 0.02
    temperature: float = 1.0
    noise_std: tuple[float, ...] = (0.3, 0.3)
    cost_source: Literal["none", "obs", "brt", "shield"] = "none"
    filter_samples: bool = False
    filter_output: bool = False
    filter_threshold: float = 0.05
    penalty: float = 1000.0
    shield_gamma: float = 0.2
    shield_weight: float = 1000.0
    repair_steps: int = 5
    repair_rate: float = 0.1
    initial_control: tuple[float, ...] | None = None
    backend: Literal["auto", "scan", "pallas", "pallas_interpret"] = "auto"
    block: int | None = None
    lookup_kernel: Literal["auto", "xla", "native"] = "auto"
    record: bool = True
    name: str = "custom"

    def __post_init__(self):
        nu = self.model.nu
        vectors = {"noise_std": nu, **({"initial_control": nu} if self.initial_control is not None else {})}
        coerce_number_fields(self, ("dt", "temperature", "filter_threshold", "penalty", "shield_gamma",
                                    "shield_weight", "repair_rate"), vectors)
        for name in ("samples", "horizon", "repair_steps", "block"):
            value = getattr(self, name)
            if is_integer(value):
                object.__setattr__(self, name, int(value))
        if not is_integer(self.samples) or self.samples < 1:
            raise ValueError(f"samples must be a positive integer, got {self.samples!r}")
        if not is_integer(self.horizon) or self.horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {self.horizon!r}")
        for name in ("dt", "temperature", "penalty", "shield_weight", "repair_rate"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
        if self.temperature < np.finfo(np.float32).tiny:  # 0 in float32: every weight 0/0
            raise ValueError(f"temperature must be at least {np.finfo(np.float32).tiny:.3g} (the smallest normal "
                             f"float32), got {self.temperature!r}")
        if not math.isfinite(self.filter_threshold):
            raise ValueError(f"filter_threshold must be finite, got {self.filter_threshold!r}")
        if len(self.noise_std) != nu or not all(math.isfinite(s) and s >= 0 for s in self.noise_std):
            raise ValueError(f"noise_std needs {nu} finite values >= 0, got {self.noise_std!r}")
        if self.cost_source not in COST_SOURCES:
            raise ValueError(f"unknown cost_source {self.cost_source!r}; valid: {', '.join(COST_SOURCES)}")
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown backend {self.backend!r}; valid: {', '.join(BACKENDS)}")
        if self.lookup_kernel not in native.LOOKUP_KERNELS:
            raise ValueError(f"unknown lookup_kernel {self.lookup_kernel!r}; valid: {', '.join(native.LOOKUP_KERNELS)}")
        if self.lookup_kernel == "native" and not isinstance(self.model, KinematicBicycle):
            raise ValueError(f"lookup_kernel='native' serves the kinematic bicycle, not {type(self.model).__name__}")
        if not 0 < self.shield_gamma <= 1:
            raise ValueError(f"shield_gamma must be in (0, 1], got {self.shield_gamma!r}")
        if not is_integer(self.repair_steps) or self.repair_steps < 0:
            raise ValueError(f"repair_steps must be an integer >= 0, got {self.repair_steps!r}")
        if self.block is not None and (not is_integer(self.block) or self.block < 1 or self.block & (self.block - 1)):
            raise ValueError(f"block must be a power of two (or None for the default), got {self.block!r}")
        if self.initial_control is not None:
            lo, hi = self.model.control_bounds()
            u0 = np.asarray(self.initial_control, np.float64)
            if u0.shape != (nu,) or not np.all(np.isfinite(u0)) or np.any(u0 < lo - 1e-6) or np.any(u0 > hi + 1e-6):
                raise ValueError(f"initial_control must be {nu} values inside the control bounds, got {self.initial_control!r}")

    @property
    def uses_guard(self) -> bool:
        """Whether the value function is read at all."""
        return self.filter_samples or self.filter_output or cost_reads_value(self)

    @property
    def program_samples(self) -> int:
        """Samples per Pallas program: ``block``, or by default 16 with the sample filter, 32 without."""
        if self.block is not None:
            return self.block
        return 16 if self.filter_samples else 32

    def for_batch(self, cars: int) -> "MPPIConfig":
        """This config for ``cars`` planners batched on one device (``vmap``).

        With the sample filter and the default block, from :data:`BATCH_CARS_FOR_WARPS`
        cars on, 32 samples per program (one thread each) instead of 16: the programs of
        the batch fill the GPU, and the second thread of a sample then costs more issue
        slots than its shorter wait on the value lookup gives back (on an H200 the
        closed loop of 8192 DualGuard cars ran 14 % faster, docs/benchmarks.md,
        "Samples per program in a batch"). Otherwise ``self``.
        """
        if not is_integer(cars) or cars < 1:
            raise ValueError(f"cars must be a positive integer, got {cars!r}")
        if self.block is None and self.filter_samples and cars >= BATCH_CARS_FOR_WARPS:
            return self.with_(block=32)
        return self

    def resolved_backend(self) -> str:
        return resolve_backend(self.backend)

    def with_(self, **changes) -> "MPPIConfig":
        return dataclasses.replace(self, **changes)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlannerState:
    """What evolves between control steps.

    Attributes:
        nominal: ``(H, nu)`` warm-start control sequence (already shifted).
        key: PRNG key for the next step's perturbations.
    """

    nominal: jax.Array
    key: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Switches:
    """The three controller switches as traced values, so one compiled planner serves
    every controller (``vmap`` over a batch of switches runs all six side by side).

    Passed to :func:`plan`, they replace the config's ``cost_source`` and
    ``filter_output``; every cost term and the output filter are then computed and the
    switches select (the selected arithmetic is the same as the static planner's). The
    sample filter is the expensive part, so the config's ``filter_samples`` stays
    static and means "may be switched on": with it False no sample is ever filtered.
    Each field is a ``(1,)`` int32 array so it is also a valid kernel operand.

    Attributes:
        cost_source: index into :data:`COST_SOURCES`.
        filter_samples: 1 to filter every sampled step.
        filter_output: 1 to filter the executed control.
    """

    cost_source: jax.Array
    filter_samples: jax.Array
    filter_output: jax.Array

    @classmethod
    def of(cls, config: "MPPIConfig") -> "Switches":
        """The switches of a (static) config."""
        as_int = lambda v: jnp.asarray([int(v)], jnp.int32)
        return cls(as_int(COST_SOURCES.index(config.cost_source)), as_int(config.filter_samples),
                   as_int(config.filter_output))

    def source(self, name: str):
        return self.cost_source[0] == COST_SOURCES.index(name)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rollouts:
    """Sampled rollouts.

    Attributes:
        states: ``(K, H + 1, nx)``, or None without ``record``.
        controls: ``(K, H, nu)`` the controls actually applied (clipped, filtered).
        costs: ``(K,)`` total cost of each sample.
        filtered: ``(K, H)`` whether the filter replaced the sampled control, or None
            without ``record``.
        filtered_steps: ``(K,)`` how many steps the filter replaced.
    """

    states: jax.Array | None
    controls: jax.Array
    costs: jax.Array
    filtered: jax.Array | None
    filtered_steps: jax.Array


@functools.partial(jax.tree_util.register_dataclass, data_fields=["words"], meta_fields=["nominal_at", "noise_at"])
@dataclasses.dataclass(frozen=True)
class PackedInputs:
    """A rollout's nominal sequence and noise as the words of one uint32 vector, which the
    fused kernel reads in place (no copy of either before it; backend ``pallas``).

    Attributes:
        words: ``(n,)`` uint32; words ``nominal_at : nominal_at + H nu`` hold the nominal
            sequence ``(H, nu)`` and words ``noise_at :`` the noise in the kernel's layout
            (:func:`dualguard.kernels.noise_layout`), each as float32 bits. Other words are not read.
        nominal_at, noise_at: static offsets.
    """

    words: jax.Array
    nominal_at: int
    noise_at: int


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlanInfo:
    """Diagnostics of one planning step.

    Attributes:
        rollouts: ``(K, H + 1, nx)`` sampled state trajectories (None without ``record``).
        costs: ``(K,)`` sample costs (all NaN when the state is not finite).
        weights: ``(K,)`` softmax weights (sum to 1).
        filter_mask: ``(K, H)`` steps where the sample filter replaced the control
            (None without ``record``).
        filter_fraction: ``()`` fraction of sampled steps the filter replaced (0 when
            the state is not finite).
        output_filtered: ``()`` whether the output filter acted (``V(x) <= threshold``:
            ``u`` is then ``u*_safe``, which may equal the plan's own ``u``) or Shield's
            repair changed ``u``.
        nominal: ``(H, nu)`` the optimised sequence before shifting (``nominal[0]`` is
            ``u`` before the output filter).
        value: ``()`` ``V(x)`` at the current state (NaN-free; outside the grid is unsafe).
        state_ok: ``()`` the input state was finite (if not, no sample counts, and ``u``
            and the next warm start are the warm start's, neither filtered nor repaired).
        finite_samples: ``()`` number of samples with a finite cost (0 when the state
            is not finite).
    """

    rollouts: jax.Array | None
    costs: jax.Array
    weights: jax.Array
    filter_mask: jax.Array | None
    filter_fraction: jax.Array
    output_filtered: jax.Array
    nominal: jax.Array
    value: jax.Array
    state_ok: jax.Array
    finite_samples: jax.Array


_PALLAS_TRITON = "jax.experimental.pallas.triton"
_NO_TRITON = (f"this JAX ({jax.__version__}) has no Pallas Triton backend ({_PALLAS_TRITON}), "
              f"which the fused rollout compiles with")


def pallas_triton_available() -> bool:
    """Whether this JAX has Pallas's Triton backend, which the fused rollout compiles with
    (JAX 0.11 deprecates it, to be removed in a later version)."""
    try:
        require_pallas_triton()
    except ValueError:
        return False
    return True


def resolve_backend(backend: str) -> str:
    """The rollout backend ``backend`` names here: ``auto`` is the fused kernel on a GPU
    (the scan, with a warning, where this JAX lacks Pallas's Triton backend) and the scan
    elsewhere."""
    if backend != "auto":
        return backend
    if jax.default_backend() != "gpu":
        return "scan"
    if not pallas_triton_available():
        warnings.warn(f"{_NO_TRITON}; backend 'auto' rolls out with the scan (on an H100 4-5 ms a plan at "
                      f"K = 1000, H = 100, against 0.3 ms with the kernel)", stacklevel=2)
        return "scan"
    return "pallas"


def check_backend(backend: str) -> None:
    """Refuses an unknown rollout backend, or the compiled kernel where JAX has no GPU
    (Triton compiles only for one) or no Pallas Triton backend, before anything is built
    with it."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if backend == "pallas":
        if jax.default_backend() != "gpu":
            raise ValueError(f"backend 'pallas' needs a GPU (JAX runs on {jax.default_backend()}); use auto or "
                             f"scan, or pallas_interpret (the kernel interpreted, slow)")
        require_pallas_triton()


def require_pallas_triton():
    """The module ``jax.experimental.pallas.triton``; ValueError naming what to do where
    this JAX lacks it (:func:`pallas_triton_available` is False)."""
    try:
        return importlib.import_module(_PALLAS_TRITON)
    except ImportError:
        raise ValueError(f"backend 'pallas': {_NO_TRITON}; use auto or scan, or a JAX that has it (0.10 and "
                         f"0.11 do)") from None


def init(config: MPPIConfig, key: jax.Array) -> PlannerState:
    """A fresh planner state with the warm start at ``initial_control``."""
    lo, hi = config.model.control_bounds()
    u0 = np.asarray(config.initial_control if config.initial_control is not None else (lo + hi) / 2, np.float32)
    return PlannerState(jnp.tile(jnp.asarray(u0)[None], (config.horizon, 1)), key)


def sample_noise(config: MPPIConfig, key: jax.Array) -> jax.Array:
    """Gaussian perturbations ``(K, H, nu)``."""
    std = jnp.asarray(config.noise_std, jnp.float32)
    return jax.random.normal(key, (config.samples, config.horizon, config.model.nu), jnp.float32) * std


def sampled_control(config: MPPIConfig, guard: ValueGrid | None, x, nominal_t, noise_t,
                    switches: Switches | None = None, native_filter: bool = False):
    """The control a sample applies at state ``x``: clipped, then filtered (on parts).

    Args:
        x: ``nx`` arrays ``(B,)`` (or scalars); nominal_t: ``nu`` scalars; noise_t: ``nu``
            arrays ``(B,)``.
        switches: traced switches (default: the config's).
        native_filter: filter with :func:`dualguard.native.sample_filter` where the plan
            runs on a CPU (:func:`native_lookups` decides).

    Returns:
        ``(u parts, drive parts, filtered (B,) bool)``: the drive is what the model's step
        reads of ``u`` (the model's ``filtered_drive_parts``).
    """
    model = config.model
    lo, hi = model.control_bounds()
    u = tuple(jnp.clip(nominal_t[i] + noise_t[i], float(lo[i]), float(hi[i])) for i in range(model.nu))
    if not config.filter_samples:
        return u, model.boxed_drive_parts(u), jnp.zeros_like(noise_t[0], dtype=bool)

    def xla_filter():
        v, grad = guard.value_and_grad_parts(x)
        return model.safe_control_parts(x, grad), v <= config.filter_threshold

    # The CPU kernel returns u*_safe where it filters and u elsewhere, which the selection
    # below keeps.
    if native_filter:
        u_safe, filtered = jax.lax.platform_dependent(
            cpu=lambda: native.sample_filter(model, guard, config.filter_threshold, x, u), default=xla_filter)
    else:
        u_safe, filtered = xla_filter()
    if switches is not None:
        filtered = filtered & (switches.filter_samples[0] > 0)
    u_out = tuple(jnp.where(filtered, us, ui) for us, ui in zip(u_safe, u))
    return u_out, model.filtered_drive_parts(filtered, u_safe, u), filtered


def native_lookups(config: MPPIConfig, guard: ValueGrid | None, switches: Switches | None = None) -> tuple[bool, bool]:
    """Which of the scan rollout's value-grid reads run on the compiled CPU kernels
    (``config.lookup_kernel``; :mod:`dualguard.native`).

    Args:
        switches: traced switches are given (every cost source is then read).

    Returns:
        ``(sample filter, V of the BRT and Shield costs)``.

    Raises:
        ValueError: ``native`` for a guard the kernels do not serve.
        dualguard.native.NativeBuildError: ``native`` and the kernels cannot be built.
    """
    filtering, costing = config.filter_samples, cost_reads_value(config, switches)
    kind = config.lookup_kernel
    if kind == "xla" or guard is None or not (filtering or costing):
        return False, False
    problem = native.grid_problem(guard)
    if problem:
        if kind == "native":
            raise ValueError(f"lookup_kernel='native' {problem}")
        return False, False
    if kind == "native":
        native.load()
    elif not (jax.default_backend() == "cpu" and native.available()):
        return False, False
    return filtering and native.supports(config.model, guard), costing


def cost_reads_value(config: MPPIConfig, switches: Switches | None = None) -> bool:
    """Whether a rollout's stage cost reads ``V``: a BRT or Shield cost, or traced
    switches (which may select either)."""
    return switches is not None or config.cost_source in ("brt", "shield")


def _value_parts(guard: ValueGrid, x, native_value: bool):
    """``V`` at ``x`` (parts): on the CPU kernel where ``native_value`` and the plan runs on
    a CPU, XLA's lookup otherwise."""
    if not native_value:
        return guard.value_parts(x)
    return jax.lax.platform_dependent(cpu=lambda: native.value_lookup(guard, x), default=lambda: guard.value_parts(x))


def advance(config: MPPIConfig, guard: ValueGrid | None, task: Any, x, u, drive, v_prev,
            switches: Switches | None = None, native_value: bool = False):
    """One model step under ``u`` and its stage cost with the safety term (on parts).

    Args:
        drive: what the model's step reads of ``u`` (from :func:`sampled_control`).
        v_prev: ``V(x)`` (read by the shield cost only).
        switches: traced switches (default: the config's).
        native_value: read ``V`` with :func:`dualguard.native.value_lookup` where the
            plan runs on a CPU (:func:`native_lookups` decides).

    Returns:
        ``(x_next parts, V(x_next) (or v_prev when unused), cost (B,))``.
    """
    zero_d = tuple(0.0 for _ in range(config.model.nd))
    x_next = config.model.step_drive_parts(x, drive, zero_d, config.dt)
    cost, v_next = arrival_cost(config, guard, task, x_next, u, v_prev, switches, native_value)
    return x_next, v_next, cost


def arrival_cost(config: MPPIConfig, guard: ValueGrid | None, task: Any, x, u, v_prev, switches: Switches | None = None,
                 native_value: bool = False):
    """The stage cost of arriving at ``x`` under ``u``, with the safety term (on parts).

    Args:
        v_prev: ``V`` of the previous state (read by the shield cost only).
        native_value: as for :func:`advance`.

    Returns:
        ``(cost (B,), V(x) (or v_prev when unused))``.
    """
    cost = task.stage_cost(x, u)
    sources = COST_SOURCES if switches is not None else (config.cost_source,)
    v = _value_parts(guard, x, native_value) if cost_reads_value(config, switches) else v_prev
    terms = {"none": 0.0}
    if "obs" in sources:
        terms["obs"] = jnp.where(task.failure_margin(x) <= 0, config.penalty, 0.0)
    if "brt" in sources:
        terms["brt"] = jnp.where(v <= 0, config.penalty, 0.0)
    if "shield" in sources:
        terms["shield"] = config.shield_weight * jnp.maximum((1.0 - config.shield_gamma) * v_prev - v, 0.0)
    if switches is None:
        return cost + terms[config.cost_source], v
    penalty = 0.0
    for name in COST_SOURCES[1:]:  # nested selects: Pallas' Triton lowering has no n-ary select
        penalty = jnp.where(switches.source(name), terms[name], penalty)
    return cost + penalty, v


def rollout_scan(config: MPPIConfig, x0, nominal, noise, guard, task, switches: Switches | None = None) -> Rollouts:
    """Sample rollouts as a ``lax.scan`` over the horizon on ``(K,)`` vectors.

    The loop is software-pipelined: iteration ``t`` steps with the control ``u_t``
    carried in from the previous iteration and computes ``u_{t+1}``. A loop carry is
    computed once, where an intermediate inside the iteration would be re-derived by
    every fusion that consumes it (XLA's CPU fusion): the filter's lookup feeds three
    state components, the stored controls and the cost, so this is about 2x faster.

    Args:
        x0: ``(nx,)`` start state; nominal: ``(H, nu)``; noise: ``(K, H, nu)``.
    """
    model = config.model
    k = noise.shape[0]
    nu = model.nu
    x = tuple(jnp.broadcast_to(x0[i], (k,)) for i in range(model.nx))
    native_filter, native_value = native_lookups(config, guard, switches)
    v0 = _initial_value(config, guard, x, switches, native_value)
    u0, drive0, filtered0 = sampled_control(config, guard, x, tuple(nominal[0, i] for i in range(nu)),
                                            tuple(noise[:, 0, i] for i in range(nu)), switches, native_filter)
    # Inputs of iteration t are those of step t + 1 (the last iteration's are unused).
    next_nominal = jnp.concatenate([nominal[1:], nominal[-1:]], 0)
    next_noise = jnp.concatenate([noise[:, 1:], noise[:, -1:]], 1)

    def body(carry, inputs):
        x, u, drive, filtered, v, total, count = carry
        nominal_t, noise_t = inputs
        x_next, v_next, cost = advance(config, guard, task, x, u, drive, v, switches, native_value)
        u_next, drive_next, filtered_next = sampled_control(
            config, guard, x_next, tuple(nominal_t[i] for i in range(nu)), tuple(noise_t[:, i] for i in range(nu)),
            switches, native_filter)
        out = (jnp.stack(x_next, -1) if config.record else None, jnp.stack(u, -1),
               filtered if config.record else None)
        return (x_next, u_next, drive_next, filtered_next, v_next, total + cost, count + filtered), out

    init = (x, u0, drive0, filtered0, v0, jnp.zeros((k,), jnp.float32), jnp.zeros((k,), jnp.int32))
    (x, *_, total, count), (xs, us, filtered) = jax.lax.scan(
        body, init, (next_nominal, jnp.swapaxes(next_noise, 0, 1)))
    total = total + task.terminal_cost(x)
    if not config.record:
        return Rollouts(None, jnp.swapaxes(us, 0, 1), total, None, count)
    states = jnp.concatenate([jnp.broadcast_to(x0, (k, 1, model.nx)), jnp.swapaxes(xs, 0, 1)], axis=1)
    return Rollouts(states, jnp.swapaxes(us, 0, 1), total, jnp.swapaxes(filtered, 0, 1), count)


def split_rollout(config: MPPIConfig, sample_sharding: jax.sharding.NamedSharding, x0, nominal, noise, guard,
                  task, switches: Switches | None = None) -> Rollouts:
    """:func:`rollout` with the ``K`` samples split over ``sample_sharding``'s devices:
    each rolls out its share of ``noise`` (``shard_map``), the rest replicated, so every
    operation of a rollout step, the CPU filter kernel's FFI call among them, runs on
    the samples of its own device."""
    mesh = sample_sharding.mesh
    replicated, split = jax.sharding.PartitionSpec(), sample_sharding.spec

    def local(x0, nominal, noise, guard, task, switches):
        return rollout(config, x0, nominal, noise, guard, task, switches)

    # check_vma=False: the scan's carries start replicated (zeros, the start state) and
    # become per-device as the samples move them, which the check would refuse.
    return jax.shard_map(local, mesh=mesh, in_specs=(replicated, replicated, split, replicated, replicated, replicated),
                         out_specs=split, check_vma=False)(x0, nominal, noise, guard, task, switches)


def _initial_value(config, guard, x, switches=None, native_value: bool = False):
    if switches is not None or config.cost_source == "shield":
        return _value_parts(guard, x, native_value)
    return jnp.zeros_like(x[0])


def rollout(config: MPPIConfig, x0, nominal, noise, guard, task, switches: Switches | None = None) -> Rollouts:
    """Dispatches to the configured rollout backend."""
    backend = config.resolved_backend()
    if backend == "scan":
        if isinstance(noise, PackedInputs):
            raise ValueError("packed rollout inputs are read by the fused kernel only (backend pallas), not by the scan")
        return rollout_scan(config, x0, nominal, noise, guard, task, switches)
    from dualguard import kernels

    return kernels.rollout_pallas(config, x0, nominal, noise, guard, task, switches,
                                  interpret=backend == "pallas_interpret")


def softmax_weights(costs: jax.Array, temperature: float) -> tuple[jax.Array, jax.Array]:
    """MPPI weights ``exp(-(S - min S) / lambda)`` normalised; non-finite costs get 0.

    Returns:
        ``(weights (K,), number of finite costs ())``; all-zero weights when none is finite.
    """
    finite = jnp.isfinite(costs)
    c = jnp.where(finite, costs, jnp.inf)
    beta = jnp.min(c)
    w = jnp.where(finite, jnp.exp(-(jnp.where(finite, c, beta) - beta) / temperature), 0.0)
    total = jnp.sum(w)
    return jnp.where(total > 0, w / jnp.where(total > 0, total, 1.0), 0.0), jnp.sum(finite)


def check_inputs(config: MPPIConfig, state: PlannerState, x, guard, task, switches=None, noise=None) -> None:
    """Shape checks at trace time (shapes are static, so this never runs inside a kernel)."""
    nx, nu, h = config.model.nx, config.model.nu, config.horizon
    if noise is not None and not isinstance(noise, PackedInputs) and jnp.shape(noise) != (config.samples, h, nu):
        raise ValueError(f"noise must have shape (samples, horizon, nu) = {(config.samples, h, nu)}, "
                         f"got {jnp.shape(noise)}")
    if jnp.shape(x) != (nx,):
        raise ValueError(f"state x must have shape ({nx},), got {jnp.shape(x)}")
    if state.nominal.shape != (h, nu):
        raise ValueError(f"planner state nominal has shape {state.nominal.shape}, config needs {(h, nu)}")
    if config.uses_guard or switches is not None:
        if guard is None:
            raise ValueError(f"controller {config.name!r} needs a value grid (guard), got None")
        if guard.spec.ndim != nx:
            raise ValueError(f"guard grid has {guard.spec.ndim} dims, the model state has {nx}")
    if task is None:
        raise ValueError("plan needs a task (cost and failure margin)")


def plan(config: MPPIConfig, state: PlannerState, x, guard: ValueGrid | None, task,
         switches: Switches | None = None,
         sample_sharding: jax.sharding.Sharding | None = None) -> tuple[PlannerState, jax.Array, PlanInfo]:
    """One MPPI step at state ``x (nx,)``.

    Args:
        switches: traced controller switches (default: the config's, static).
        sample_sharding: where the ``K`` samples are computed, as a sharding of the
            ``(K, H, nu)`` perturbations (:func:`dualguard.placement.sample_split`): XLA then rolls out each
            device's share on that device and sums the update over them. The perturbations
            are the same on any number of devices, so the plan is too, up to the order of
            the sums over samples.

    Returns:
        ``(next_state, u (nu,), info)``.
    """
    check_inputs(config, state, x, guard, task, switches)
    state, key = split_key(state)
    noise = sample_noise(config, key)
    if sample_sharding is not None:
        noise = jax.lax.with_sharding_constraint(noise, sample_sharding)
    return plan_with_noise(config, state, x, guard, task, noise, switches, sample_sharding)


def split_key(state: PlannerState) -> tuple[PlannerState, jax.Array]:
    """``(state with the next plan's key, the key of this plan's perturbations)``, as
    :func:`plan` splits them."""
    key, sub = jax.random.split(state.key)
    return PlannerState(state.nominal, key), sub


def plan_with_noise(config: MPPIConfig, state: PlannerState, x, guard, task, noise, switches=None,
                    sample_sharding: jax.sharding.NamedSharding | None = None):
    """:func:`plan` with given perturbations ``noise (K, H, nu)`` (for reference tests), or
    with :class:`PackedInputs` (whose nominal sequence must be ``state.nominal``)."""
    check_inputs(config, state, x, guard, task, switches, noise)
    model = config.model
    x = jnp.asarray(x, jnp.float32)
    lo, hi = (jnp.asarray(b) for b in model.control_bounds())
    state_ok = jnp.all(jnp.isfinite(x))
    if sample_sharding is None:
        out = rollout(config, x, state.nominal, noise, guard, task, switches)
    else:
        out = split_rollout(config, sample_sharding, x, state.nominal, noise, guard, task, switches)
    # Rollouts from a non-finite state are meaningless even where a task's cost stays
    # finite there (a field lookup gives its finite outside value): no sample counts.
    costs = jnp.where(state_ok, out.costs, jnp.nan)
    weights, finite = softmax_weights(costs, config.temperature)
    # A sample of weight 0 (a non-finite cost) may hold NaN controls, and 0 * NaN is NaN.
    weighted = jnp.where(weights[:, None, None] > 0, out.controls, 0.0)
    averaged = jnp.einsum("k,khu->hu", weights, weighted)
    nominal = jnp.clip(jnp.where(finite > 0, averaged, state.nominal), lo, hi)
    u = nominal[0]
    changed = jnp.zeros((), bool)
    shield = config.cost_source == "shield" if switches is None else switches.source("shield")
    if config.repair_steps and (switches is not None or shield):
        repaired, did = shield_repair(model, guard, x, u, config.dt, config.shield_gamma,
                                      config.repair_steps, config.repair_rate)
        u, changed = jnp.where(shield, repaired, u), did & shield
    if switches is not None or config.filter_output:
        filtered_u, active = least_restrictive(model, guard, x, u, config.filter_threshold)
        if switches is not None:
            active = active & (switches.filter_output[0] > 0)
        u, changed = jnp.where(active, filtered_u, u), changed | active
    # A non-finite state tells the filters nothing (its value is the outside value, its
    # gradient zero, so u*_safe would be an arbitrary corner of the control box): keep
    # the warm start's control, which no sample (all count as non-finite) moved.
    u, changed = jnp.where(state_ok, u, nominal[0]), changed & state_ok
    value = guard.value(x) if guard is not None else jnp.zeros((), jnp.float32)
    shifted = jnp.concatenate([nominal[1:], nominal[-1:]], axis=0)
    # Samples from a non-finite state read the outside value, so the filter "replaced" all
    # of them; none of that reaches the car, so none is counted.
    fraction = jnp.where(state_ok, jnp.sum(out.filtered_steps) / (config.samples * config.horizon), 0.0)
    info = PlanInfo(out.states, costs, weights, out.filtered, fraction, changed, nominal, value, state_ok, finite)
    return PlannerState(shifted, state.key), u, info


def nominal_trajectory(config: MPPIConfig, x0, controls, guard=None):
    """States ``(H + 1, nx)`` from rolling ``controls (H, nu)`` through the model (no noise).

    With ``config.filter_samples`` the filter is applied along the way, as in the samples.
    """
    model = config.model

    def body(x, u):
        if config.filter_samples:
            u, _ = least_restrictive(model, guard, x, u, config.filter_threshold)
        nxt = model.step(x, u, None, config.dt)
        return nxt, nxt

    _, xs = jax.lax.scan(body, jnp.asarray(x0, jnp.float32), controls)
    return jnp.concatenate([jnp.asarray(x0, jnp.float32)[None], xs], 0)
