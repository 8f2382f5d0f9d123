"""The closed loop: planner and MJX car in one jitted ``lax.scan``, ``vmap`` over episodes.

Every control step: observe (with noise) -> plan -> step MJX -> events, with no host
round trip. Per step it records what the evaluation and the viewer need, including
the model mismatch: the MJX state change against the kinematic model's prediction for
the executed control, as a velocity error in x and y (m/s) comparable to the planner's
disturbance bound, and a heading-rate error (rad/s).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from dualguard import mppi
from sim import env as env_lib


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepRecord:
    """One control step (arrays gain leading axes ``(episodes, steps)`` in a run).

    Attributes:
        state: ``(4,)`` true ``(x, y, theta, v)`` after the step.
        control: ``(2,)`` executed ``(V, delta)``.
        filtered: ``()`` the output filter (or Shield repair) changed the control.
        sample_filtered: ``()`` fraction of sampled steps the sample filter replaced.
        value: ``()`` ``V`` of the BRT at the true state before the step.
        cost: ``()`` the paper's stage cost (13) at the true state, without penalty.
        mismatch: ``(3,)`` MJX minus kinematic prediction: x and y velocity (m/s), yaw rate (rad/s).
        active: ``()`` the episode was still running during this step.
    """

    state: jax.Array
    control: jax.Array
    filtered: jax.Array
    sample_filtered: jax.Array
    value: jax.Array
    cost: jax.Array
    mismatch: jax.Array
    active: jax.Array


def start(config: mppi.MPPIConfig, env: env_lib.Env, key):
    """An episode's initial ``(EnvState, PlannerState, loop key)``."""
    k_env, k_plan, k_loop = jax.random.split(key, 3)
    return env_lib.reset(env, k_env), mppi.init(config, k_plan), k_loop


def control_step(config: mppi.MPPIConfig, env: env_lib.Env, guard, task, state, planner, key,
                 switches: mppi.Switches | None = None):
    """One control period: observe, plan, step MJX; returns ``(state, planner, StepRecord)``.

    With ``switches`` the controller is chosen by traced switches (see :class:`mppi.Switches`).
    """
    model = config.model
    dt = env.control_dt
    obs = env_lib.observe(env, state, key)
    truth = env_lib.true_state(env, state)
    planner_new, u, info = mppi.plan(config, planner, obs[:3], guard, task, switches)
    nxt = env_lib.step(env, state, u)
    truth_next = env_lib.true_state(env, nxt)
    predicted = model.step(truth[:3], u, None, dt)
    dtheta_true = jnp.angle(jnp.exp(1j * (truth_next[2] - truth[2])))
    dtheta_pred = jnp.angle(jnp.exp(1j * (predicted[2] - truth[2])))
    mismatch = jnp.concatenate([(truth_next[:2] - predicted[:2]) / dt, ((dtheta_true - dtheta_pred) / dt)[None]])
    parts = tuple(truth[i] for i in range(3))
    record = StepRecord(
        state=truth_next, control=u, filtered=info.output_filtered, sample_filtered=info.filter_fraction,
        value=guard.value(truth[:3]) if guard is not None else jnp.float32(jnp.nan),
        cost=task.stage_cost(parts, (truth[3], u[1])), mismatch=mismatch, active=~state.done)
    return nxt, planner_new, record


def run(config: mppi.MPPIConfig, env: env_lib.Env, guard, task, keys, num_steps: int | None = None,
        switches: mppi.Switches | None = None, devices=None):
    """All episodes batched: ``(final states, records)`` with leading ``(N,)``, as numpy.

    The batch is sharded over ``devices`` (default: every visible device, on every host
    of a ``jax.distributed`` job) with a ``NamedSharding`` on its leading axis; one
    device is the same program with a one-device mesh. The loop stops as soon as every
    episode has ended (or after ``num_steps``); records of the steps it did not run are
    zeros with ``active = False``.

    Args:
        keys: ``(N,)`` PRNG keys, one episode each.
        switches: optional traced switches with leading ``(N,)`` (one controller per
            episode), so one compiled loop runs every controller side by side.
        devices: the devices to spread the batch over.

    The planner runs as ``config.for_batch`` of the episodes on each device (its
    samples per program can differ from a single car's). Compiled once per (planner
    config, environment, shapes, switches, mesh).
    """
    if num_steps is None:
        num_steps = env.max_steps
    elif not isinstance(num_steps, (int, np.integer)) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive integer (or None: the episode's), got {num_steps!r}")
    devices = list(devices or jax.devices())
    n = keys.shape[0]
    padded = -(-n // len(devices)) * len(devices)
    # Pad to a multiple of the device count with copies of episodes (dropped below).
    pad = lambda a: pad_batch(a, padded)
    keys = pad(jax.random.key_data(keys) if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key) else keys)
    batch, (keys, switches), (env, guard, task) = mesh_placement(
        devices, (keys, jax.tree_util.tree_map(pad, switches)), (env, guard, task))
    out = run_placed(config, num_steps, batch, env, guard, task, keys, switches)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        out = multihost_utils.process_allgather(out, tiled=True)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[:n], out)


def pad_batch(a, size: int) -> np.ndarray:
    """``a (n, ...)`` grown to ``(size, ...)`` by repeating its rows in turn (``size >= n >= 1``),
    so that even one episode fills a batch of eight devices."""
    a = np.asarray(a)
    return np.take(a, np.arange(size) % a.shape[0], axis=0)


def mesh_placement(devices, batched, replicated):
    """Lays pytrees out on a one-axis mesh over ``devices``, as :func:`run` runs on it.

    Args:
        batched: arrays (the same on every process) whose leading axis, a multiple of
            ``len(devices)``, is split over the devices.
        replicated: arrays copied whole to every device.

    Returns:
        ``(batch sharding, batched, replicated)``, the trees as global ``jax.Array`` s.
    """
    mesh = Mesh(np.asarray(devices), ("batch",))
    batch, every = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    place = lambda tree, sharding: jax.tree_util.tree_map(lambda a: global_array(np.asarray(a), sharding), tree)
    return batch, place(batched, batch), place(replicated, every)


def global_array(x: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """``x`` (the same on every process) as one array laid out by ``sharding``."""
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def _run_impl(config, num_steps, batch, env, guard, task, keys, switches):
    """The closed loop of :func:`run` on inputs already placed by :func:`mesh_placement`
    (``batch`` their batch sharding), returning device arrays ``(final states, records)``.
    The planner runs as ``config.for_batch`` of the cars on each device."""
    config = config.for_batch(keys.shape[0] // batch.mesh.size)
    sw_axis = None if switches is None else 0
    constrain = lambda tree: jax.tree_util.tree_map(lambda a: jax.lax.with_sharding_constraint(a, batch), tree)
    state, planner, loop_keys = constrain(jax.vmap(lambda k: start(config, env, k))(keys))
    # Jitted, the step is traced once: its shapes (for the record buffers) come from the
    # trace the loop body then reuses. Inlined, the loop compiles as if it were not jitted:
    # a nested call changed XLA's loop optimisations on a GPU (190 kernels a step instead of
    # 149, 4 % slower; docs/benchmarks.md, "Closed loop").
    def control_steps(st, pl, k, sw):
        return control_step(config, env, guard, task, st, pl, k, sw)

    step = jax.jit(jax.vmap(control_steps, in_axes=(0, 0, 0, sw_axis)), inline=True)
    record_shape = jax.eval_shape(step, state, planner, loop_keys, switches)[2]
    buffers = constrain(jax.tree_util.tree_map(
        lambda a: jnp.zeros((a.shape[0], num_steps) + a.shape[1:], a.dtype), record_shape))

    def cond(carry):
        t, state, *_ = carry
        return (t < num_steps) & ~jnp.all(state.done)

    def body(carry):
        t, state, planner, buffers = carry
        step_keys = jax.vmap(lambda k: jax.random.fold_in(k, t))(loop_keys)
        state, planner, record = step(state, planner, step_keys, switches)
        buffers = jax.tree_util.tree_map(lambda b, r: b.at[:, t].set(r), buffers, record)
        return t + 1, constrain(state), constrain(planner), constrain(buffers)

    _, final, _, records = jax.lax.while_loop(cond, body, (jnp.int32(0), state, planner, buffers))
    return final, records


run_placed = jax.jit(_run_impl, static_argnums=(0, 1, 2))
