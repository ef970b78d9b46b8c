"""The solvers and equilibrium methods by the names a scene gives them.

``[solver] kind`` picks a class from :data:`SOLVERS`, ``[solver] equilibrium`` a method
from :data:`EQUILIBRIA`; the scene's validation, the CLI's ``--solver`` choices and
``warpfinger.run.simulate`` all read these tables, so a new solver is a new module plus
one line here (docs/extending.md). Entries are import paths, loaded on first use, so that
reading a scene or ``warpfinger --help`` does not import Warp.
"""

from __future__ import annotations

import importlib

SOLVERS: dict[str, str] = {
    "explicit": "warpfinger.fem.solvers.explicit:SolverExplicit",
    "xpbd": "warpfinger.fem.solvers.xpbd:SolverXPBD",
    "implicit": "warpfinger.fem.solvers.implicit:SolverImplicit",
}
"""``[solver] kind`` -> ``module:Class`` of a :class:`warpfinger.fem.solvers.base.Solver`."""

EQUILIBRIA: dict[str, str] = {
    "newton": "warpfinger.fem.solvers.equilibrium:NewtonEquilibrium",
    "relax": "warpfinger.fem.solvers.equilibrium:RelaxEquilibrium",
}
"""``[solver] equilibrium`` -> ``module:Class`` of a settle / quasi-static method; the
scene may also say ``auto`` (:func:`warpfinger.fem.solvers.equilibrium.equilibrium_for`)."""


def _load(table: dict[str, str], name: str, what: str):
    try:
        module, attr = table[name].split(":")
    except KeyError:
        raise KeyError(f"{what} {name!r}: must be one of {', '.join(table)}") from None
    return getattr(importlib.import_module(module), attr)


def solver_class(kind: str):
    """The solver class registered as ``kind``."""
    return _load(SOLVERS, kind, "solver kind")


def equilibrium_class(method: str):
    """The equilibrium method registered as ``method`` (not ``auto``)."""
    return _load(EQUILIBRIA, method, "equilibrium method")
