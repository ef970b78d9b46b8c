"""Element families, keyed by polynomial order (a new family: a file plus a line here)."""

from warpfinger.fem.elements.base import ElementFamily
from warpfinger.fem.elements.p1 import TetP1
from warpfinger.fem.elements.p2 import TetP2

ELEMENT_FAMILIES: dict[int, type[ElementFamily]] = {1: TetP1, 2: TetP2}
"""Element family of each order."""


def element_family(order: int) -> type[ElementFamily]:
    """The family of ``order``; ValueError naming the known orders otherwise."""
    try:
        return ELEMENT_FAMILIES[order]
    except KeyError:
        raise ValueError(f"element order {order!r}: known orders "
                         f"{sorted(ELEMENT_FAMILIES)}") from None
