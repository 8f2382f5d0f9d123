"""The planner as a car's controller calls it from Python: ``u = controller(x)``, once per
control step, the planner state kept on the device between calls.

Every buffer a call hands to the device or gets back costs the host time (about 10 us an
output on an H200; docs/benchmarks.md, "Fewer buffers per call"). :func:`jit_plan`
(``placement``) takes five (the state's two leaves, ``x``, guard, task) and returns eleven
(the state, ``u`` and the info's leaves); a :class:`Controller`'s call takes four (the state
packed into one word array, ``x``, guard, task) and returns three (the packed state, ``u``
in pinned host memory, the packed info): the same plan, to float32 rounding.

Where the fused kernel rolls out (backend ``pallas``, no sample split), the packed state
also holds the next call's perturbations in the kernel's layout, drawn at the end of the
call before: the kernel reads them and the nominal sequence from the words in place, so
the GPU starts with the rollout (on three H100 hosts that took 0.01-0.08 ms off
DualGuard's call; docs/benchmarks.md, "The noise drawn a call ahead").
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dualguard import kernels, mppi, placement


def pack_words(tree) -> jax.Array:
    """The leaves of ``tree`` (32-bit or bool dtypes) as one ``(n,)`` uint32 array, in leaf
    order (a bool as 0 or 1)."""
    return jnp.concatenate([_to_words(jnp.ravel(jnp.asarray(leaf))) for leaf in jax.tree_util.tree_leaves(tree)])


def _to_words(flat: jax.Array) -> jax.Array:
    return flat.astype(jnp.uint32) if flat.dtype == jnp.bool_ else jax.lax.bitcast_convert_type(flat, jnp.uint32)


def _from_words(words: jax.Array, dtype) -> jax.Array:
    return words != 0 if dtype == jnp.bool_ else jax.lax.bitcast_convert_type(words, dtype)


def unpack_words(words: jax.Array, like):
    """The tree :func:`pack_words` packed into ``words (n,)``; ``like`` is a tree of the same
    structure whose leaves have the shapes and dtypes (``jax.ShapeDtypeStruct`` or arrays)."""
    leaves, treedef = jax.tree_util.tree_flatten(like)
    out, start = [], 0
    for leaf in leaves:
        size = int(np.prod(leaf.shape))
        out.append(_from_words(words[start:start + size], leaf.dtype).reshape(leaf.shape))
        start += size
    return jax.tree_util.tree_unflatten(treedef, out)


def state_layout(config: mppi.MPPIConfig, key):
    """The shapes and dtypes of ``mppi.init(config, key)`` (``key`` an array or its shape
    and dtype), checked to pack into words."""
    return check_packable(jax.eval_shape(functools.partial(mppi.init, config), key), "the planner state",
                          " (pass a raw key, e.g. jax.random.PRNGKey(seed), not a typed one)")


def check_packable(layout, what: str, hint: str = ""):
    """``layout`` (a tree of arrays, tracers or shapes and dtypes), after checking that
    :func:`pack_words` can hold every leaf (32-bit or bool); ValueError naming the leaf
    otherwise."""
    for path, leaf in jax.tree_util.tree_flatten_with_path(layout)[0]:
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key) or (
                leaf.dtype != jnp.bool_ and jnp.dtype(leaf.dtype).itemsize != 4):
            raise ValueError(f"{what}'s {jax.tree_util.keystr(path)} is {leaf.dtype}; a Controller packs "
                             f"32-bit and bool leaves only{hint}")
    return layout


class Controller:
    """:func:`dualguard.mppi.plan` for ``config``, driving one car: ``u = controller(x)``.

    Args:
        config: the planner (``record`` is ignored: a controller keeps no trajectories).
        guard, task: the plan's value grid and task, placed once on the devices.
        key: PRNG key of the first plan (``jax.random.PRNGKey(seed)``).
        sample_devices: split the ``K`` samples over these devices
            (:func:`dualguard.placement.sample_split`; scan backend only); ``None``: JAX's
            default device.
        poll: wait for ``u`` by polling whether it is ready (one host core spins for the
            plan's duration) instead of blocking on it; ``None``: poll where no device of
            the plan is a CPU (on a CPU the spin would take a core from XLA's threads).
            On an H100 polling took 0.004-0.012 ms off a call (docs/benchmarks.md, "An
            H100 host under the per-call target, and polling for the control").

    Each call plans from the state the previous one returned and returns ``u (nu,)`` as a
    NumPy array, read from pinned host memory. :attr:`state` unpacks the planner state and
    :attr:`info` the last call's :class:`dualguard.mppi.PlanInfo`. A key, state or info
    that cannot be packed (a typed key; 64-bit leaves, with ``jax_enable_x64``) is refused
    here, a ValueError naming the leaf.
    """

    def __init__(self, config: mppi.MPPIConfig, guard, task, key: jax.Array, sample_devices=None,
                 poll: bool | None = None):
        config = config.with_(record=False)
        if sample_devices is not None:
            sample_devices = tuple(sample_devices)
            placement.check_sample_split(config, sample_devices)
        device = placement.default_device()
        self.poll = all(d.platform != "cpu" for d in sample_devices or (device,)) if poll is None else bool(poll)
        key_like = jax.ShapeDtypeStruct(jnp.shape(key), jnp.asarray(key).dtype)
        self._step, self.layout = _packed_step(config, device, sample_devices, key_like)
        self._config = config
        self._args = placement.replicate((guard, task), sample_devices)
        check_packable(self._info_layout, "the plan info")
        self._words = placement.replicate(_initial_words(config, mppi.init(config, key), sample_devices),
                                          sample_devices)
        self._info_words = None

    def __call__(self, x) -> np.ndarray:
        """Plans at ``x (nx,)`` and returns ``u (nu,)``."""
        self._words, u, self._info_words = self._step(self._words, x, *self._args)
        if self.poll:
            while not u.is_ready():
                pass
        return np.asarray(u)

    @property
    def info(self) -> mppi.PlanInfo | None:
        """The last call's plan info (without sample trajectories); None before the first call."""
        return None if self._info_words is None else unpack_words(self._info_words, self._info_layout)

    @functools.cached_property
    def _info_layout(self):
        x_like = jax.ShapeDtypeStruct((self._config.model.nx,), jnp.float32)
        return jax.eval_shape(functools.partial(mppi.plan, self._config), self.layout, x_like, *self._args)[2]

    @property
    def state(self) -> mppi.PlannerState:
        """The planner state the next call plans from."""
        return unpack_words(self._words, self.layout)


@functools.lru_cache(maxsize=32)  # bounded: each entry keeps its compiled executables alive
def _packed_step(config: mppi.MPPIConfig, device: jax.Device, sample_devices, key_like: jax.ShapeDtypeStruct):
    """The jitted ``(words, x, guard, task) -> (words, u, info words)`` and the state's layout."""
    layout = state_layout(config, key_like)
    split = None if sample_devices is None else placement.sample_split(sample_devices, config.samples)
    options = (placement.control_to_host_options(device) if split is None
               else placement.replicated_options(split.mesh, control_to_host=True))

    def step(words, x, guard, task):
        state = unpack_words(words, layout)
        if draws_ahead(config, sample_devices):
            nominal_at, noise_at = word_offsets(layout)
            inputs = mppi.PackedInputs(words, nominal_at, noise_at)
            state, u, info = mppi.plan_with_noise(config, mppi.split_key(state)[0], x, guard, task, inputs)
            words = with_next_noise(config, state)
        else:
            state, u, info = mppi.plan(config, state, x, guard, task, sample_sharding=split)
            words = pack_words(state)
        if split is not None:  # gather the info's per-sample leaves first, as jit_plan's outputs are
            info = jax.lax.with_sharding_constraint(info, options["in_shardings"])
        return words, u, pack_words(check_packable(info, "the plan info"))

    return jax.jit(step, in_shardings=options["in_shardings"], out_shardings=options["out_shardings"],
                   compiler_options=placement.PER_CALL_COMPILER_OPTIONS), layout


def draws_ahead(config: mppi.MPPIConfig, sample_devices) -> bool:
    """Whether a :class:`Controller` keeps the next call's perturbations in its words: where
    the fused kernel rolls out, on one device."""
    return sample_devices is None and config.resolved_backend() != "scan"


def word_offsets(layout) -> tuple[int, int]:
    """``(where the nominal sequence starts, how many words)`` in :func:`pack_words` of a
    planner state of ``layout``."""
    leaves = jax.tree_util.tree_leaves(layout)
    sizes = [int(np.prod(leaf.shape)) for leaf in leaves]
    first = next(i for i, leaf in enumerate(leaves) if leaf is layout.nominal)
    return sum(sizes[:first]), sum(sizes)


def with_next_noise(config: mppi.MPPIConfig, state: mppi.PlannerState) -> jax.Array:
    """``state``'s words, then the perturbations that :func:`dualguard.mppi.plan` rolls out
    from it, in the kernel's layout (:func:`dualguard.kernels.noise_layout`)."""
    noise = kernels.noise_layout(config, mppi.sample_noise(config, mppi.split_key(state)[1]))
    return jnp.concatenate([pack_words(state), _to_words(noise.reshape(-1))])


def _initial_words(config: mppi.MPPIConfig, state: mppi.PlannerState, sample_devices) -> jax.Array:
    return with_next_noise(config, state) if draws_ahead(config, sample_devices) else pack_words(state)
