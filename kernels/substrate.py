"""Sensor substrate: axial bars along the bottom face, the film's in-plane stiffness.

Energy
------
A bend sensor's polyester film (Young's modulus E, thickness t, width w) is bonded to
the bottom face over its length l. Its axial stiffness E t w is thousands of times that
of the silicone beneath, its bending stiffness negligible beside the finger's, so it is
modelled by its stretching energy alone: bars between consecutive bottom-face nodes of
each node row along x under the film. Bar b (nodes a, c; rest length L0) carries the
film width w_b of its row (the row's share of w) over the fraction phi_b of its length
that the film covers, and stores

    E_b = (k_b / 2) (L - L0)^2,    k_b = phi_b E t w_b / L0  [N/m],  L = |x_c - x_a|,

the energy of a film piece of length phi_b L0 and cross-section t w_b at the uniform
engineering strain (L - L0) / L0: (1/2) E t w_b phi_b L0 strain^2.

Derivative
----------
With n = (x_c - x_a) / L, dL/dx_c = n = -dL/dx_a, so

    f_c = -dE_b/dx_c = -k_b (L - L0) n,    f_a = +k_b (L - L0) n.

The pair is equal and opposite along the bar: momentum and angular momentum are kept.
The tension T_b = k_b (L - L0) [N]; a fully covered bar carries E t w_b strain.

Stiffness, for the time step
----------------------------
The bar's Hessian block is H = k_b n n^T + (T_b / L)(I - n n^T), and its nodes' rows are
[H, -H]: Gershgorin on M^-1 K gives omega_s^2 <= max_a (1 / m_a) sum_{b at a} 2 ||H||,
with ||H|| = max(k_b, |T_b| / L) = k_b while |L - L0| < L (any stretch below 100 %), so
the bound is the constant max_a 2 sum_b k_b / m_a (host side).

Precision: float32; x_c - x_a is formed from the compensated positions q + q_lo, and
L - L0 is resolved to about ulp(L) / (L - L0) relative (1e-4 at 0.1 % strain on a 3 mm bar).
"""

import warp as wp


@wp.func
def bar_force(xa: wp.vec3, xc: wp.vec3, rest_length: float, k: float):
    """Force on node c, -dE/dxc = -k (L - L0) n [N] (node a gets its negative)."""
    d = xc - xa
    length = wp.length(d)
    return -k * (length - rest_length) / length * d


@wp.kernel
def bar_force_kernel(q: wp.array(dtype=wp.vec3), q_lo: wp.array(dtype=wp.vec3),
                     bars: wp.array(dtype=wp.int32, ndim=2), rest_length: wp.array(dtype=float),
                     stiffness: wp.array(dtype=float), f: wp.array(dtype=wp.vec3)):
    """f += the substrate bars' forces [N]; one thread per bar."""
    b = wp.tid()
    a = bars[b, 0]
    c = bars[b, 1]
    # The difference of nearby coordinates first, then the low parts: exact to rounding.
    xa = wp.vec3(0.0)
    xc = (q[c] - q[a]) + (q_lo[c] - q_lo[a])
    fc = bar_force(xa, xc, rest_length[b], stiffness[b])
    wp.atomic_add(f, c, fc)
    wp.atomic_sub(f, a, fc)

