"""Fused GPU rollout: one Pallas (Triton) kernel for all samples and all steps.

A ``lax.scan`` rollout launches a few kernels per step (about 10 us each on a GPU), so
at H = 100 the launches alone cost about 1 ms. Here each program takes
``config.program_samples`` samples (one or two threads each) and loops over the horizon
in registers; value grids and task arrays stay in global memory (L2-resident) and are
gathered per step. The step is built from the code the scan backend runs
(:func:`dualguard.mppi.sampled_control`, :func:`dualguard.mppi.arrival_cost` and the
model's step, which :func:`dualguard.mppi.advance` combines there), so the two backends
compute the same function (a test keeps them equal).

Layouts: noise ``(H, nu, K)``, states ``(H + 1, nx, K)``, controls ``(H, nu, K)``,
filter flags ``(H, K)``: the sample axis is last so each row is a contiguous vector.

The nominal sequence and the noise may also come as :class:`~dualguard.mppi.PackedInputs`,
the words of one vector that the kernel reads in place: a
:class:`~dualguard.controller.Controller` keeps its planner state and the next call's
noise so, and then nothing runs on the GPU before the kernel.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from dualguard import mppi


def _full_spec(shape):
    return pl.BlockSpec(shape, lambda i: (0,) * len(shape))


def padded_samples(config) -> int:
    """``K`` rounded up to whole programs."""
    return -(-config.samples // config.program_samples) * config.program_samples


def noise_layout(config, noise: jax.Array) -> jax.Array:
    """Perturbations ``(K, H, nu)`` in the kernel's layout ``(H, nu, K_pad)`` (zeros pad)."""
    noise_t = jnp.transpose(noise, (1, 2, 0))
    return jnp.pad(noise_t, ((0, 0), (0, 0), (0, padded_samples(config) - config.samples)))


def check_packed(packed: "mppi.PackedInputs", nominal_words: int, noise_words: int) -> None:
    """ValueError unless ``packed`` holds a 1-D uint32 vector with ``nominal_words`` words
    at ``nominal_at`` and ``noise_words`` at ``noise_at`` (the kernel does not check its
    reads)."""
    shape, dtype = jnp.shape(packed.words), jnp.result_type(packed.words)
    if len(shape) != 1 or dtype != jnp.uint32:
        raise ValueError(f"packed rollout inputs must be a 1-D uint32 vector, got {dtype}{list(shape)}")
    for name, start, size in (("nominal sequence", packed.nominal_at, nominal_words),
                              ("noise", packed.noise_at, noise_words)):
        if start < 0 or start + size > shape[0]:
            raise ValueError(f"packed rollout inputs: the {name}'s {size} words from word {start} do not fit "
                             f"in the {shape[0]} words given")


def rollout_pallas(config, x0, nominal, noise, guard, task, switches=None, interpret: bool = False) -> "mppi.Rollouts":
    """Sample rollouts in one kernel; same contract as :func:`dualguard.mppi.rollout_scan`,
    except that ``noise`` may be :class:`~dualguard.mppi.PackedInputs` (whose nominal
    sequence is then the one rolled out, ``nominal`` unused)."""
    model = config.model
    nx, nu = model.nx, model.nu
    k, h = config.samples, config.horizon
    block = config.program_samples
    k_pad = padded_samples(config)
    packed = noise if isinstance(noise, mppi.PackedInputs) else None
    if packed is None:
        inputs = [jnp.asarray(nominal, jnp.float32).reshape(-1), noise_layout(config, noise)]
        specs = [_full_spec((h * nu,)), pl.BlockSpec((h, nu, block), lambda i: (0, 0, i))]
    else:
        check_packed(packed, h * nu, h * nu * k_pad)
        inputs, specs = [packed.words], [_full_spec(packed.words.shape)]
    leaves, treedef = jax.tree_util.tree_flatten((guard, task, switches))
    for leaf in leaves:
        if jnp.ndim(leaf) != 1:
            raise ValueError(f"guard, task and switch leaves must be 1-D for the fused kernel, got shape {jnp.shape(leaf)}")
    n_leaves = len(leaves)
    record = config.record

    def kernel(x0_ref, *refs):
        if packed is None:
            (nominal_ref, noise_ref), refs = refs[:2], refs[2:]
            nominal_at = lambda j: nominal_ref[j]
            noise_at = lambda t, i: noise_ref[t, i, :]
        else:
            words_ref, refs = refs[0], refs[1:]
            as_float = lambda w: jax.lax.bitcast_convert_type(w, jnp.float32)
            nominal_at = lambda j: as_float(words_ref[packed.nominal_at + j])
            first = packed.noise_at + pl.program_id(0) * block
            noise_at = lambda t, i: as_float(words_ref[pl.ds(first + (t * nu + i) * k_pad, block)])
        leaf_refs = refs[:n_leaves]
        outs = refs[n_leaves:]
        controls_ref, cost_ref, count_ref = outs[:3]
        states_ref, filtered_ref = outs[3:] if record else (None, None)
        guard_k, task_k, switches_k = jax.tree_util.tree_unflatten(treedef, list(leaf_refs))
        zeros = jnp.zeros((block,), jnp.float32)
        x = tuple(zeros + x0_ref[i] for i in range(nx))
        if record:
            for i in range(nx):
                states_ref[0, i, :] = x[i]
        v0 = mppi._initial_value(config, guard_k, x, switches_k)
        zero_d = tuple(0.0 for _ in range(model.nd))

        # Iteration t adds the cost of arriving at x_t (under u_{t-1}) before it filters
        # and steps from x_t: both lookups then depend on x_t only, so their loads are in
        # flight together, one memory round trip per step instead of two. The sum is the
        # same, in the same order, as the scan's.
        def body(t, carry):
            x, u_prev, v, total, count = carry
            cost, v_at_x = mppi.arrival_cost(config, guard_k, task_k, x, u_prev, v, switches_k)
            arrived = t > 0
            nominal_t = tuple(nominal_at(t * nu + i) for i in range(nu))
            noise_step = tuple(noise_at(t, i) for i in range(nu))
            u, drive, filtered = mppi.sampled_control(config, guard_k, x, nominal_t, noise_step, switches_k)
            x_next = model.step_drive_parts(x, drive, zero_d, config.dt)
            for i in range(nu):
                controls_ref[t, i, :] = u[i]
            if record:
                for i in range(nx):
                    states_ref[t + 1, i, :] = x_next[i]
                filtered_ref[t, :] = filtered.astype(jnp.float32)
            return (x_next, u, jnp.where(arrived, v_at_x, v), jnp.where(arrived, total + cost, total),
                    count + filtered.astype(jnp.float32))

        u_init = tuple(zeros + nominal_at(i) for i in range(nu))
        x, u_last, v, total, count = jax.lax.fori_loop(0, h, body, (x, u_init, v0, zeros, zeros))
        cost, _ = mppi.arrival_cost(config, guard_k, task_k, x, u_last, v, switches_k)
        cost_ref[:] = total + cost + task_k.terminal_cost(x)
        count_ref[:] = count

    out_shape = [
        jax.ShapeDtypeStruct((h, nu, k_pad), jnp.float32),
        jax.ShapeDtypeStruct((k_pad,), jnp.float32),
        jax.ShapeDtypeStruct((k_pad,), jnp.float32),
    ]
    out_specs = [
        pl.BlockSpec((h, nu, block), lambda i: (0, 0, i)),
        pl.BlockSpec((block,), lambda i: (i,)),
        pl.BlockSpec((block,), lambda i: (i,)),
    ]
    if record:
        out_shape += [jax.ShapeDtypeStruct((h + 1, nx, k_pad), jnp.float32),
                      jax.ShapeDtypeStruct((h, k_pad), jnp.float32)]
        out_specs += [pl.BlockSpec((h + 1, nx, block), lambda i: (0, 0, i)), pl.BlockSpec((h, block), lambda i: (0, i))]
    in_specs = [_full_spec((nx,))] + specs
    in_specs += [_full_spec(jnp.shape(leaf)) for leaf in leaves]
    compiler_params = None
    if not interpret:
        plgpu = mppi.require_pallas_triton()
        compiler_params = plgpu.CompilerParams(num_warps=max(1, min(4, block // 32)), num_stages=1)
    outputs = pl.pallas_call(
        kernel,
        out_shape=tuple(out_shape),
        grid=(k_pad // block,),
        in_specs=in_specs,
        out_specs=out_specs,
        interpret=interpret,
        compiler_params=compiler_params,
        name="dualguard_rollout",
    )(jnp.asarray(x0, jnp.float32), *inputs, *leaves)
    controls, costs, count = outputs[:3]
    states = filtered = None
    if record:
        states = jnp.transpose(outputs[3][:, :, :k], (2, 0, 1))
        filtered = jnp.transpose(outputs[4][:, :k], (1, 0)) > 0.5
    return mppi.Rollouts(
        states=states,
        controls=jnp.transpose(controls[:, :, :k], (2, 0, 1)),
        costs=costs[:k],
        filtered=filtered,
        filtered_steps=count[:k].astype(jnp.int32),
    )
