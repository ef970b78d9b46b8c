"""The interface every energy term of the discrete model implements.

The model's total potential is a sum of terms (deviatoric Yeoh, volumetric, follower
pressure, gravity, point load, contact, substrate), each over an element family that is
passed in. Newton-type solvers see the terms' host side (float64): value, gradient and
Hessian, summed by :mod:`warpfinger.fem.assembly`. Explicit stepping sees their device
side: force launches into ``state.particle_f`` and a bound on the highest frequency the
term adds, which limits the stable step. A term implements what it has; the base class
says which parts are missing (``None``), so a solver can refuse a term it cannot use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass
class Loads:
    """The loads a term reads at one evaluation (host, float64, SI)."""

    pressure: np.ndarray
    """Gauge pressure of each cavity [Pa], shape (cavity_count,)."""
    point_force: np.ndarray
    """Point force [N], shape (3,)."""


@dataclass
class HessianBlocks:
    """A term's Hessian as dense element blocks: H = sum_e P_e^T blocks[e] P_e.

    ``conn[e]`` lists the k nodes of block e; ``blocks[e]`` is (3k, 3k), rows and columns
    ordered node-major (node 0 x, y, z, node 1 x, ...). The assembler scatters them into
    one sparse matrix whose pattern it caches per ``conn``.
    """

    conn: np.ndarray
    """Node indices of each block, shape (E, k), int."""
    blocks: np.ndarray
    """Block values [N/m], shape (E, 3k, 3k), float64."""
    fixed_pattern: bool = True
    """Whether ``conn`` is the same at every call (element and face blocks), so the
    assembler may cache its scatter map; False for blocks that come and go (contact)."""
    low_rank: tuple | None = None
    """(B, w): a further part B^T diag(w) B, B sparse (m, 3 node_count), w (m,) [N/m]
    (the nodal volume's rank-one parts, which couple a node's second ring; solvers keep
    it factored, see ``SolverStatic._descent``); or (B, C) with C a sparse (m, m) matrix:
    the part B^T C^-1 B (the consistent pressure mass of ``VolumetricCorner``)."""
    matrix: sp.spmatrix | None = None
    """A further part given as a sparse (3 node_count)^2 matrix (couplings of more nodes
    than one block holds, e.g. the edge-smoothed strain's G^T C G)."""


class EnergyTerm:
    """One additive part E_t(x) of the total potential.

    Host methods take node positions ``x`` [m], shape (node_count, 3), float64, and the
    :class:`Loads`; the gradient is dE_t/dx (the term's force is its negative).
    """

    name: str = "term"

    def energy(self, x: np.ndarray, loads: Loads) -> float:
        """E_t(x) [J]."""
        raise NotImplementedError

    def gradient(self, x: np.ndarray, loads: Loads) -> np.ndarray:
        """dE_t/dx [N], shape (node_count, 3)."""
        raise NotImplementedError

    def hessian(self, x: np.ndarray, loads: Loads) -> HessianBlocks | None:
        """d^2 E_t/dx^2 as element blocks, or None for a term linear in x."""
        return None

    linear: bool = False
    """A load linear in x (E_t = -f . x): its gradient does not depend on x, and the
    static solver folds it into one constant nodal force (``load_force``)."""

    def load_force(self, loads: Loads) -> np.ndarray:
        """-dE_t/dx [N], (node_count, 3), of a ``linear`` term."""
        raise NotImplementedError

    def max_step(self, x: np.ndarray, step: np.ndarray) -> float:
        """The largest alpha <= 1 for which x + alpha step is admissible for this term (a
        line search starts there); 1 where the term sets no limit."""
        return 1.0

    # --- device side (explicit stepping), optional ------------------------------------

    def add_forces(self, state, control, f) -> None:
        """Add the term's forces -dE_t/dx at ``state`` into the device array ``f``."""
        raise NotImplementedError

    def limit_dt(self, state, dt: float) -> float:
        """The largest stable step [s] no longer than ``dt`` that this term allows."""
        return dt
