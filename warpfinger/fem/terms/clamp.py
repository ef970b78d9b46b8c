"""The clamp: held components and their targets, eliminated from the unknowns.

Not an energy term: the solvers remove the fixed components (``Model.fixed_mask``) from
the system, holding them at ``Control.target``. One object says which components are free
and restricts vectors and matrices to them, so every solver eliminates them the same way.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


class Clamp:
    """Fixed-component mask and targets.

    Args:
        fixed: (node_count, 3) bool, True where a component is held. The array is kept
            by reference: changing it changes the clamp.
    """

    def __init__(self, fixed: np.ndarray):
        self.fixed = fixed

    @classmethod
    def from_mask(cls, mask: np.ndarray) -> Clamp:
        """From a ``Model.fixed_mask`` bit mask (1 x, 2 y, 4 z)."""
        mask = np.asarray(mask)
        return cls(np.stack([(mask & bit) != 0 for bit in (1, 2, 4)], axis=1))

    @property
    def free(self) -> np.ndarray:
        """Free components, flattened node-major, (3 node_count,) bool."""
        return ~self.fixed.ravel()

    def hold(self, x: np.ndarray, target: np.ndarray) -> np.ndarray:
        """``x`` with the held components set to ``target``, in place."""
        x[self.fixed] = target[self.fixed]
        return x

    def zero(self, r: np.ndarray) -> np.ndarray:
        """``r`` (node_count, 3) with the held components zeroed, in place."""
        r[self.fixed] = 0.0
        return r

    def restrict(self, K: sp.spmatrix, free: np.ndarray | None = None) -> sp.csr_matrix:
        """K[free][:, free] (rows and columns of the free components)."""
        free = self.free if free is None else free
        return K.tocsr()[free][:, free]
