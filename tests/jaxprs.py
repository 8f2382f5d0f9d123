"""Reading traced programs in tests."""

from __future__ import annotations

import jax.extend.core


def equations(jaxpr) -> list[tuple]:
    """``(enclosing Jaxpr, equation)`` of every equation in ``jaxpr`` (a ``Jaxpr``), nested
    ones included, in program order."""
    found = []
    for eqn in jaxpr.eqns:
        found.append((jaxpr, eqn))
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            found.extend(equations(sub))
    return found


def pallas_grids(jaxpr) -> list[tuple[int, ...]]:
    """The launch grid of every ``pallas_call`` in ``jaxpr``, nested ones included, in
    program order."""
    return [eqn.params["grid_mapping"].grid for _, eqn in pallas_calls(jaxpr)]


def pallas_calls(jaxpr) -> list[tuple]:
    """``(enclosing Jaxpr, equation)`` of every ``pallas_call`` in ``jaxpr``, nested ones
    included, in program order."""
    return [(outer, eqn) for outer, eqn in equations(jaxpr) if eqn.primitive.name == "pallas_call"]


def primitive_names(jaxpr) -> list[str]:
    """The primitive of every equation in ``jaxpr``, nested ones included, in program order."""
    return [eqn.primitive.name for _, eqn in equations(jaxpr)]
