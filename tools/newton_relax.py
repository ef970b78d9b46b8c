"""``SolverStatic`` behind ``SolverExplicit.relax``'s call, for the tools/ scripts."""

from __future__ import annotations

import sys
from types import SimpleNamespace

from warpfinger.fem.solvers.static import NewtonFailure, SolverStatic


class NewtonAsRelax:
    """``relax(state, control, tol)`` by Newton along the load path of successive calls.

    Each call solves from the loads of the previous call (none for the first, the settle
    from the rest shape); past a limit point Newton's pseudo-transient continuation
    carries on (the steps then say so), and where that fails too (``NewtonFailure``) the
    level is relaxed by ``explicit`` from the last iterate, as ``simulate`` does. The
    result has ``steps`` (Newton iterations, or a text naming the
    relaxation's steps), ``converged``, ``residual`` and ``motion``.
    """

    def __init__(self, model, scene, explicit, contact=None):
        self.static = SolverStatic(model, scene.solver, contact=contact)
        self.explicit = explicit
        self.previous = None

    def relax(self, state, control, tol, max_steps=None):
        try:
            before = self.static.continuations
            r = self.static.solve(state, control, tol=tol, previous=self.previous)
            steps = r.iterations if self.static.continuations == before else (
                f"{r.iterations:,}, past a limit point")
            r = SimpleNamespace(steps=steps, converged=r.converged,
                                residual=r.residual, motion=0.0)
        except NewtonFailure as exc:
            print(f"  {exc}; relaxing from there", file=sys.stderr, flush=True)
            x = self.explicit.relax(state, control, tol=tol)
            r = SimpleNamespace(steps=f"newton+{x.steps:,} relax", converged=x.converged,
                                residual=x.residual, motion=x.motion)
        if self.previous is None:
            self.previous = self.static.model.control()
        self.previous.pressure.assign(control.pressure)
        self.previous.point_force.assign(control.point_force)
        return r
