"""The CRP grasping objects (CRP Sec. A.1, Table 1) as bodies of different compliance.

Every object is a rigid core on a free joint with two spring-loaded pads on its grasped sides
(+y towards the fingers, -y towards the thumb). A pad slides inwards on a joint with stiffness
``stiffness`` [N/m], so squeezing the object by ``d`` metres takes ``stiffness * d`` newtons, and
the object counts as crushed once a pad's spring force passes ``crush_force`` (a grape bursts, a
foam cup creases, a steel ruler never does). The values are our reading of "objects of different
stiffness" (the paper lists them, not their properties): sizes fit the hand's span, masses and
friction are the objects' usual ones, and the stiffness and crush force span the range from a
grape to a steel ruler (whose pad bottoms out at its travel long before its crush force: it never crushes). Contact with the pads is the only thing that differs between objects for the hand. No single
grip suits all: the smooth 150 g apple needs 1.5 N per side (``m g / 2 mu``), as much as crushes a
grape or a foam cup.
"""
from __future__ import annotations

import dataclasses

PAD_THICK = 0.003          # pad half-thickness along y [m]
PAD_MASS = 0.002           # each pad [kg]


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One graspable object.

    Attributes:
      name: registry name.  shape: ``"sphere"``, ``"cylinder"`` or ``"box"`` (the core).
      half_width: the core's half extent along the grasp axis y [m].  half_height: along z [m].
      mass: total mass [kg].  stiffness: each pad's spring [N/m].  crush_force: a pad force above
        this crushes the object [N].  friction: surface friction coefficient.
      crush_full: the bottle's crush force once full [N] (the poured water stiffens its walls);
        ``None``: ``crush_force`` whatever is poured.
    """
    name: str
    shape: str
    half_width: float
    half_height: float
    mass: float
    stiffness: float
    crush_force: float
    friction: float = 1.0
    crush_full: float | None = None

    @property
    def travel(self) -> float:
        """How far a pad can be pushed in before the core stops it [m]."""
        return min(0.012, 0.6 * self.half_width)


GRASP_OBJECTS = (
    ObjectSpec("foam_cup", "cylinder", 0.026, 0.040, 0.010, 150.0, 1.5),
    ObjectSpec("toy_football", "sphere", 0.025, 0.025, 0.060, 300.0, 6.0, friction=0.8),
    ObjectSpec("grape", "sphere", 0.011, 0.011, 0.008, 400.0, 1.5, friction=0.6),
    ObjectSpec("apple", "sphere", 0.027, 0.027, 0.150, 3000.0, 15.0, friction=0.5),
    ObjectSpec("band_aid", "box", 0.008, 0.025, 0.005, 2000.0, 8.0),
    ObjectSpec("steel_ruler", "box", 0.004, 0.040, 0.040, 5000.0, 60.0, friction=0.4),
    ObjectSpec("toy_baseball", "sphere", 0.024, 0.024, 0.100, 1500.0, 20.0, friction=0.8),
    ObjectSpec("sprayer_1", "cylinder", 0.022, 0.050, 0.120, 1000.0, 10.0, friction=0.6),
    ObjectSpec("sprayer_2", "cylinder", 0.020, 0.045, 0.090, 800.0, 8.0, friction=0.6),
    ObjectSpec("plastic_bottle", "cylinder", 0.025, 0.050, 0.030, 500.0, 3.0, friction=0.6),
)
"""The ten grasping objects of CRP Table 1, in the paper's order."""

BOTTLE = ObjectSpec("bottle", "cylinder", 0.025, 0.055, 0.030, 800.0, 2.5, friction=0.5, crush_full=6.0)
"""The empty bottle of the dynamic-holding task; 250 g of water are poured into it. Empty, its thin
wall buckles at 2.5 N; full, it takes 6 N. Holding the full bottle (0.28 kg, friction 0.5) needs
2.75 N per side, more than crushes it empty: no single grip does both, the grip has to follow the
load."""

OBJECTS = {o.name: o for o in (*GRASP_OBJECTS, BOTTLE)}


def get_object(name: str) -> ObjectSpec:
    """The object called ``name``; an unknown name is a ValueError listing the known ones."""
    if name not in OBJECTS:
        raise ValueError(f"unknown object {name!r}; known: {', '.join(OBJECTS)}")
    return OBJECTS[name]
