"""Sums the terms' Hessian blocks into one sparse matrix, with cached scatter maps.

A :class:`~warpfinger.fem.terms.base.HessianBlocks` says H = sum_e P_e^T blocks[e] P_e.
For blocks whose connectivity does not change (elements, pressure faces, bars) the map
from each block entry to its slot in the CSR data array is computed once per set of
connectivities (a sort of the (row, column) pairs) and reused: an assembly is then one
weighted ``np.bincount`` over the entries, with no COO build or duplicate summing. Blocks
that come and go (contact pairs) are added through COO, and ready-made sparse parts
(``matrix``) as they are. Blocks over the same connectivity are added before the scatter.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from warpfinger.fem.terms.base import HessianBlocks


def block_indices(conn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of every entry of the (3k x 3k) blocks over ``conn`` (E, k), C order."""
    dof = (3 * conn[:, :, None] + np.arange(3)).reshape(conn.shape[0], -1)   # (E, 3k)
    n = dof.shape[1]
    return np.repeat(dof, n, axis=1).ravel(), np.tile(dof, (1, n)).ravel()


def _key(conn: np.ndarray):
    return (conn.shape, hash(np.ascontiguousarray(conn).tobytes()))


class Assembler:
    """Assembles (3 node_count)^2 CSR matrices from Hessian blocks.

    Args:
        node_count: Nodes of the model.
    """

    def __init__(self, node_count: int):
        self.shape = (3 * node_count, 3 * node_count)
        self._maps = {}

    def _scatter_map(self, conns: tuple):
        """(indptr, indices, CSR slot of every block entry, conn after conn) of the union
        pattern of ``conns``."""
        key = tuple(_key(c) for c in conns)
        if key not in self._maps:
            n = self.shape[1]
            parts = [block_indices(c) for c in conns]
            lin = np.concatenate([r.astype(np.int64) * n + c for r, c in parts])
            uniq, slot = np.unique(lin, return_inverse=True)
            indptr = np.searchsorted(uniq // n, np.arange(self.shape[0] + 1)).astype(np.int32)
            indices = (uniq % n).astype(np.int32)
            self._maps[key] = (indptr, indices, slot.ravel())
        return self._maps[key]

    def assemble(self, parts: list[HessianBlocks]) -> tuple[sp.csr_matrix, tuple | None]:
        """(sum of the parts' blocks and matrices as CSR, the low-rank part (B, w) or None).

        At most one part may carry a low-rank term (the nodal volume's).
        """
        fixed, varying, extra, low_rank = {}, [], [], None
        for part in parts:
            if part is None:
                continue
            if part.low_rank is not None:
                if low_rank is not None:
                    raise ValueError("Assembler: more than one low-rank Hessian part")
                low_rank = part.low_rank
            if part.matrix is not None:
                extra.append(part.matrix)
            if len(part.conn) == 0:
                continue
            if not part.fixed_pattern:
                varying.append(part)
                continue
            k = _key(part.conn)
            if k in fixed:
                fixed[k] = (fixed[k][0], fixed[k][1] + part.blocks)
            else:
                fixed[k] = (part.conn, part.blocks)
        K = self._fixed(list(fixed.values()))
        for part in varying:
            rows, cols = block_indices(part.conn)
            K = K + sp.coo_matrix((part.blocks.ravel(), (rows, cols)), shape=self.shape).tocsr()
        for m in extra:
            K = K + m
        return K.tocsr(), low_rank

    def _fixed(self, groups) -> sp.csr_matrix:
        if not groups:
            return sp.csr_matrix(self.shape)
        indptr, indices, slot = self._scatter_map(tuple(c for c, _ in groups))
        values = np.concatenate([b.ravel() for _, b in groups])
        data = np.bincount(slot, weights=values, minlength=len(indices))
        return sp.csr_matrix((data, indices, indptr), shape=self.shape)
