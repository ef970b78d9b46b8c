"""Time stepping and equilibrium: explicit dynamics, XPBD, Newton statics.

Every solver implements :class:`warpfinger.fem.solvers.base.Solver` and is registered by
its scene name in :data:`SOLVERS` (``registry.py``; docs/extending.md).
"""

from warpfinger.fem.solvers.registry import EQUILIBRIA, SOLVERS, equilibrium_class, solver_class

__all__ = ["SOLVERS", "EQUILIBRIA", "solver_class", "equilibrium_class"]
