"""Reading traced programs in tests."""

from __future__ import annotations

import jax.extend.core


def pallas_grids(jaxpr) -> list[tuple[int, ...]]:
    """The launch grid of every ``pallas_call`` in ``jaxpr`` (a ``Jaxpr``), nested ones
    included, in program order."""
    return [eqn.params["grid_mapping"].grid for _, eqn in pallas_calls(jaxpr)]


def pallas_calls(jaxpr) -> list[tuple]:
    """``(enclosing Jaxpr, equation)`` of every ``pallas_call`` in ``jaxpr``, nested ones
    included, in program order."""
    calls = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "pallas_call":
            calls.append((jaxpr, eqn))
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            calls.extend(pallas_calls(sub))
    return calls


def primitive_names(jaxpr) -> list[str]:
    """The primitive of every equation in ``jaxpr``, nested ones included, in program order."""
    names = []
    for eqn in jaxpr.eqns:
        names.append(eqn.primitive.name)
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            names.extend(primitive_names(sub))
    return names
