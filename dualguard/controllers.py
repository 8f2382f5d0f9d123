"""The six controllers of the paper, as settings of one planner.

Each name fixes the three ablation switches (as in the DualGuard authors' experiment
profiles); everything else comes from the caller's base settings.

=================  ===========  ==============  =============
name               cost source  filter samples  filter output
=================  ===========  ==============  =============
obs_penalty        obs          no              no
brt_penalty        brt          no              no
obs_penalty_lrf    obs          no              yes
brt_penalty_lrf    brt          no              yes
shield_mppi        shield       no              no (CBF repair instead)
dualguard          none         yes             yes
=================  ===========  ==============  =============
"""

from __future__ import annotations

import dataclasses

from dualguard.mppi import MPPIConfig

CONTROLLERS: dict[str, dict] = {
    "obs_penalty": dict(cost_source="obs", filter_samples=False, filter_output=False),
    "brt_penalty": dict(cost_source="brt", filter_samples=False, filter_output=False),
    "obs_penalty_lrf": dict(cost_source="obs", filter_samples=False, filter_output=True),
    "brt_penalty_lrf": dict(cost_source="brt", filter_samples=False, filter_output=True),
    "shield_mppi": dict(cost_source="shield", filter_samples=False, filter_output=False),
    "dualguard": dict(cost_source="none", filter_samples=True, filter_output=True),
}

CONTROLLER_NAMES = tuple(CONTROLLERS)

LABELS = {
    "obs_penalty": "Obs. penalty MPPI",
    "brt_penalty": "BRT penalty MPPI",
    "obs_penalty_lrf": "Obs. penalty MPPI + LRF",
    "brt_penalty_lrf": "BRT penalty MPPI + LRF",
    "shield_mppi": "Shield-MPPI",
    "dualguard": "DualGuard MPPI",
}


def controller_config(name: str, base: MPPIConfig) -> MPPIConfig:
    """``base`` with the switches of controller ``name``.

    Raises:
        ValueError: unknown name (the message lists the valid ones).
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; valid: {', '.join(CONTROLLER_NAMES)}")
    return dataclasses.replace(base, name=name, **CONTROLLERS[name])


def parse_controllers(spec: str) -> tuple[str, ...]:
    """``"all"`` or a comma-separated list of names, validated, in registry order if ``all``."""
    if spec.strip() == "all":
        return CONTROLLER_NAMES
    names = tuple(n.strip() for n in spec.split(",") if n.strip())
    if not names:
        raise ValueError(f"no controller named in {spec!r}; valid: all, {', '.join(CONTROLLER_NAMES)}")
    for n in names:
        if n not in CONTROLLERS:
            raise ValueError(f"unknown controller {n!r}; valid: all, {', '.join(CONTROLLER_NAMES)}")
        if names.count(n) > 1:
            raise ValueError(f"controller {n!r} named twice in {spec!r}")
    return names
