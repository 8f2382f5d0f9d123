"""Domain randomisation of the plant: ranges in, ``PlantParams`` pytrees out.

``sample_params(config, key)`` draws each parameter uniformly from its range; it is
pure and vmaps over keys (``vmap(sample_params, in_axes=(None, 0))``), giving a batch
of params for ``vmap(step, in_axes=(None, 0, 0, 0))``. Every range defaults to the
nominal value, so ``RandomizationConfig()`` samples ``nominal_params()`` exactly.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from dualguard.dynamics import is_integer
from sim.plant import PlantParams

_FIELDS = ("friction_scale", "mass_scale", "gain_scale", "lag_tau")
SEED_LIMIT = 2 ** 32  # jax.random.PRNGKey keeps 32 bits of a seed: 2**32 would replay seed 0


def check_seed(seed, name: str = "seed") -> int:
    """``seed`` (a Python or NumPy integer) as an int in ``[0, 2**32)``, else a ValueError
    naming ``name``."""
    if not is_integer(seed) or not 0 <= seed < SEED_LIMIT:
        raise ValueError(f"{name} must be an integer in [0, 2**32), got {seed!r}")
    return int(seed)


@dataclasses.dataclass(frozen=True)
class RandomizationConfig:
    """Uniform ranges ``(lo, hi)`` per parameter; ``lo == hi`` fixes it.

    Attributes:
        friction_scale: multiplier on sliding friction of tyres and ground.
        mass_scale: multiplier on the car's masses and inertias.
        gain_scale: multiplier on the drive motors' velocity gain.
        lag_tau: time constant (s) of a first-order lag on the speed command.
    """

    friction_scale: tuple[float, float] = (1.0, 1.0)
    mass_scale: tuple[float, float] = (1.0, 1.0)
    gain_scale: tuple[float, float] = (1.0, 1.0)
    lag_tau: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        for name in _FIELDS:
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"{name} must satisfy finite lo <= hi, got ({lo!r}, {hi!r})")
            if name == "lag_tau" and lo < 0:
                raise ValueError(f"lag_tau must be >= 0, got ({lo!r}, {hi!r})")
            if name != "lag_tau" and lo <= 0:
                raise ValueError(f"{name} must be > 0, got ({lo!r}, {hi!r})")


def nominal_params() -> PlantParams:
    """Parameters that leave the model unchanged (``step`` gives the ``params=None`` result)."""
    one = jnp.ones(())
    return PlantParams(friction_scale=one, mass_scale=one, gain_scale=one, lag_tau=0.0 * one)


def sample_params(config: RandomizationConfig, key: jax.Array) -> PlantParams:
    """One draw of ``PlantParams`` (each a ``()`` array) from ``config``'s ranges."""
    keys = jax.random.split(key, len(_FIELDS))
    values = {}
    for name, k in zip(_FIELDS, keys):
        lo, hi = getattr(config, name)
        values[name] = jax.random.uniform(k, (), minval=lo, maxval=hi)
    return PlantParams(**values)
