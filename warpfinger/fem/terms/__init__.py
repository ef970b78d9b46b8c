"""Energy terms of the discrete model, and the registry of their classes.

A solver's potential is the sum of a list of terms (``warpfinger.fem.terms.base``); a new
term is one new file plus one line in ``TERMS`` (docs/terms.md).
"""

from warpfinger.fem.terms.base import EnergyTerm, HessianBlocks, Loads
from warpfinger.fem.terms.clamp import Clamp
from warpfinger.fem.terms.contact import Contact
from warpfinger.fem.terms.gravity import Gravity
from warpfinger.fem.terms.inertia import Inertia
from warpfinger.fem.terms.point_load import PointLoad
from warpfinger.fem.terms.pressure import FollowerPressure
from warpfinger.fem.terms.pressure_curved import FollowerPressureCurved
from warpfinger.fem.terms.quadrature import QuadraturePoints
from warpfinger.fem.terms.substrate import Substrate
from warpfinger.fem.terms.volumetric import VolumetricElement, VolumetricNodal
from warpfinger.fem.terms.volumetric_corner import VolumetricCorner
from warpfinger.fem.terms.yeoh import YeohDeviatoric
from warpfinger.fem.terms.yeoh_qp import YeohDeviatoricQP

TERMS: dict[str, type[EnergyTerm]] = {
    "yeoh": YeohDeviatoric,
    "volumetric-element": VolumetricElement,
    "volumetric-nodal": VolumetricNodal,
    "pressure": FollowerPressure,
    "yeoh-qp": YeohDeviatoricQP,
    "volumetric-corner": VolumetricCorner,
    "pressure-curved": FollowerPressureCurved,
    "gravity": Gravity,
    "point-load": PointLoad,
    "contact": Contact,
    "substrate": Substrate,
    "inertia": Inertia,
}
"""Term class of each name (``EnergyTerm.name``)."""


def model_terms(model, ref, family, *, contact=None, substrate=None,
                pressure_mass: str = "lumped") -> list[EnergyTerm]:
    """The terms of ``model``: deviatoric Yeoh, the volumetric scheme of ``ref``, pressure
    (if the model has cavity faces), gravity, the point load (if it has load nodes),
    contact and substrate (if given: a ``ContactPenalty``, a ``SubstrateStrip``).

    Quadratic elements take the quadrature-point terms: Yeoh at the rule's points, the
    corner-averaged volume (P2/P1) and pressure on the curved 6-node faces."""
    if family.order == 1:
        terms = [TERMS["yeoh"](family, ref),
                 TERMS["volumetric-nodal" if ref.nodal else "volumetric-element"](family, ref)]
        if len(ref.faces):
            terms.append(TERMS["pressure"](family, ref, model))
    else:
        if not ref.nodal or ref.domains is not None:
            raise ValueError(f"element family {family.name}: only the corner-averaged "
                             "volumetric scheme (volumetric = \"nodal\") and element "
                             "deviatoric strain (deviatoric = \"element\" or \"auto\") apply")
        qp = QuadraturePoints.from_model(model)
        terms = [TERMS["yeoh-qp"](family, qp, ref.c10, ref.c20, ref.c30),
                 TERMS["volumetric-corner"](family, qp, ref.bulk, pressure_mass)]
        faces6 = model.mesh.pressure_faces6
        if faces6 is not None and len(faces6):
            terms.append(TERMS["pressure-curved"](family, faces6, model.mesh.pressure_face6_cavity))
    terms.append(TERMS["gravity"](family, model.node_mass_np, ref.gravity))
    if model.load_node_count:
        terms.append(TERMS["point-load"](family, model.load_nodes.numpy(),
                                         model.load_weights.numpy().astype("float64"),
                                         model.node_count, model))
    if contact is not None:
        terms.append(TERMS["contact"](family, contact, model))
    if substrate is not None:
        terms.append(TERMS["substrate"](family, substrate))
    return terms


__all__ = ["EnergyTerm", "HessianBlocks", "Loads", "Clamp", "TERMS", "model_terms",
           *(c.__name__ for c in TERMS.values())]
