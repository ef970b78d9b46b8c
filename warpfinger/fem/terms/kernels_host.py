"""Host side of ``kernels.hessian.tet_hessian_kernel``: device arrays held once per mesh.

The kernel runs on the CPU device in float64 (the Newton solver's host arithmetic), so the
element blocks come back as NumPy arrays without a transfer from an accelerator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from warpfinger.kernels import hessian as kh


@dataclass
class TetKernelInputs:
    """The per-tet constants of the kernel (float64, CPU device)."""

    tets: wp.array
    dm_inv: wp.array
    rest_volume: wp.array
    volume_scale: wp.array
    c10: float
    c20: float
    c30: float
    bulk: float
    count: int

    @classmethod
    def of(cls, ref) -> TetKernelInputs:
        """From a ``ReferenceModel``; V' = 1 / (6 det Dm^-1), so that v / V' = det F."""
        d = "cpu"
        return cls(tets=wp.array(ref.tets.astype(np.int32), dtype=wp.int32, device=d),
                   dm_inv=wp.array(ref.dm_inv, dtype=wp.mat33d, device=d),
                   rest_volume=wp.array(ref.rest_volume, dtype=wp.float64, device=d),
                   volume_scale=wp.array(1.0 / (6.0 * np.linalg.det(ref.dm_inv)),
                                         dtype=wp.float64, device=d),
                   c10=ref.c10, c20=ref.c20, c30=ref.c30, bulk=ref.bulk,
                   count=len(ref.tets))


def tet_hessian(inp: TetKernelInputs, x: np.ndarray, *, deviatoric: bool, volumetric: int,
                p_held: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(blocks (E, 12, 12) [N/m], dv_e/dx (E, 4, 3) [m^2]) at ``x`` (n, 3): the kernel's
    deviatoric part and volumetric part ``volumetric`` (0 none, 1 element, 2 nodal
    geometric with ``p_held`` (E,) [Pa])."""
    d = "cpu"
    blocks = wp.empty((inp.count, 12, 12), dtype=wp.float64, device=d)
    grad_v = wp.empty((inp.count, 4), dtype=wp.vec3d, device=d)
    p = np.zeros(inp.count) if p_held is None else np.ascontiguousarray(p_held, np.float64)
    wp.launch(kh.tet_hessian_kernel, dim=inp.count,
              inputs=[wp.array(np.ascontiguousarray(x, np.float64), dtype=wp.vec3d, device=d),
                      inp.tets, inp.dm_inv, inp.rest_volume, inp.volume_scale,
                      wp.array(p, dtype=wp.float64, device=d),
                      inp.c10, inp.c20, inp.c30, inp.bulk, int(deviatoric), int(volumetric)],
              outputs=[blocks, grad_v], device=d)
    return blocks.numpy(), grad_v.numpy()
