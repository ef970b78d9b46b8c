"""Settle and quasi-static solves by the scene's ``[solver] equilibrium`` method.

Two methods are registered (``registry.EQUILIBRIA``): ``newton``, the static solver
(:class:`~warpfinger.fem.solvers.static.SolverStatic`: exact tangent, sparse LU), which
falls back on the solver's relaxation past a limit point of the load path; and ``relax``,
the time-stepping solver's own damped dynamic relaxation (``relax.py``). ``auto`` picks
newton where the solver says Newton can stand in for it (``Solver.tangent_missing`` is
None: the explicit solver without substrate strips), else relax.
"""

from __future__ import annotations

from dataclasses import dataclass

from warpfinger.errors import WarpfingerError
from warpfinger.fem.solvers.registry import equilibrium_class


@dataclass
class Equilibrium:
    """Outcome of a settle or quasi-static solve, whichever method ran it."""

    method: str
    """``newton``, ``relax`` or ``newton+relax`` (Newton, then relaxation past a limit)."""
    steps: int
    """Newton iterations, or relaxation steps."""
    residual: float
    """Largest free-node residual force over the reference force [-]."""
    motion: float
    """Relaxation only: the last window's motion bound [-] (0 for Newton)."""
    converged: bool


def equilibrium_for(config, solver):
    """The equilibrium method of ``config.equilibrium`` for ``solver``, built (Newton with
    the solver's contact term, if it has one).

    Raises:
        WarpfingerError: ``newton`` asked of a solver it cannot stand in for.
    """
    from warpfinger.fem.solvers.base import term_named

    contact = term_named(solver.terms, "contact")
    method = getattr(config, "equilibrium", "auto")
    missing = solver.tangent_missing()
    if method == "auto":
        method = "relax" if missing else "newton"
    elif method == "newton" and missing:
        raise WarpfingerError(f"solver.equilibrium = \"newton\" is not available with "
                              f"{missing}; use \"relax\" or \"auto\"")
    return equilibrium_class(method)(solver, config, contact=contact)


class RelaxEquilibrium:
    """The solver's dynamic relaxation."""

    name = "relax"

    def __init__(self, solver, config=None, *, contact=None):
        self.solver = solver

    def solve(self, state, control, *, tol: float, previous=None) -> Equilibrium:
        r = self.solver.relax(state, control, tol=tol)
        return Equilibrium(self.name, int(r.steps), float(r.residual), float(r.motion),
                           bool(r.converged))


class NewtonEquilibrium:
    """Newton statics along the load path from ``previous``; relaxation past a limit."""

    name = "newton"

    def __init__(self, solver, config=None, *, contact=None):
        from warpfinger.fem.solvers.static import SolverStatic

        self.solver = solver
        self.static = SolverStatic(solver.model, config, contact=contact)

    def solve(self, state, control, *, tol: float, previous=None) -> Equilibrium:
        from warpfinger.fem.solvers.static import NewtonFailure

        try:
            r = self.static.solve(state, control, tol=tol, previous=previous)
        except NewtonFailure:
            # Past a limit point of the load path (a chamber snapping through) there is no
            # nearby equilibrium to continue to; damped dynamics finds the one beyond,
            # starting from the last equilibrium Newton reached.
            r = self.solver.relax(state, control, tol=tol)
            return Equilibrium("newton+relax", int(r.steps), float(r.residual),
                               float(r.motion), bool(r.converged))
        return Equilibrium(self.name, int(r.iterations), float(r.residual), 0.0,
                           bool(r.converged))
