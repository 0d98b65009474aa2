"""The parts of uMPC-ART's assembly tasks (Sec. 4, Fig. 3) as MjSpec geometry: what the FR3 holds
(the ``part``) and what it mates with (the ``fixture``), from boxes and convex meshes, which both
backends collide (MJX has no box-cylinder pair).

The IndustRealKit and disc-brake parts, rebuilt at the FR3's reach (``PARTS``; m):

- cylinder pegs (8/12/16 mm) into round holes and orthogonal (square) pegs (8/12/16 mm) into square
  holes, 0.5 mm diametral clearance;
- gears (20/40/60 mm outer diameter) onto a 10 mm shaft, 0.5 mm clearance (the teeth, which mesh
  with no other gear here, are left out);
- 2- and 3-prong plugs: 5 mm round prongs under a housing, into square socket holes 0.5 mm wider;
- the disc brake: the wheel bearing (bore 30 mm, outer 50 mm) onto the spindle and the wheel disc
  (bore 60 mm, outer 120 mm) onto the hub, 0.5 mm clearance.

Three fixtures, each with its mating face at z = 0 of its frame (z up) and a ``CHAMFER`` lead-in:
``bore`` (one round hole: ``HOLE_FACES`` boxes tangent to its circle), ``plate`` (square holes cut
from axis-aligned boxes) and ``shaft`` (a convex prism of ``2 HOLE_FACES`` sides on a base block).
Two held shapes, built in the *tip frame* (z up from the tip, the part's lowest face on its axis):
``prongs`` (one or more convex prisms, round with ``2 HOLE_FACES`` sides or square, with a
``PEG_CHAMFER`` at the tip, under an optional housing box) and ``ring`` (a bore of ``HOLE_FACES``
boxes whose lead-in faces down).
"""
from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

HOLE_FACES = 8                    # faces of a round bore; a round prism has twice as many
HOLE_DEPTH = 0.03                 # depth of the holes and height of the shafts [m]
HOLE_WALL, HOLE_BLOCK = 0.012, 0.04   # a round hole's wall thickness; the fixture's half side [m]
CHAMFER, PEG_CHAMFER = 0.001, 0.0005
PEG_LEN = 0.05                    # a peg's length [m]
CLEARANCE = 0.0005                # diametral [m]


@dataclasses.dataclass(frozen=True)
class PartSpec:
    """One part and its fixture.

    Attributes:
      family: the paper's task class (``peg``, ``plug``, ``car``): a skill is trained on one part of
        a class and evaluated on all of them.
      held: ``prongs`` or ``ring``; fixture: ``bore``, ``plate`` or ``shaft`` (module docstring).
      size: prong diameter (round) or side (square), or the shaft's diameter (rings) [m].
      section: ``round`` or ``square`` prongs.
      prongs: ``(n, 2)`` prong axes in the tip frame [m].
      prong_len: the prongs' length below the housing (or the whole peg) [m].
      housing: ``(half x, half y, height)`` of a plug's body above its prongs [m], or ``()``.
      outer, thickness: a ring's outer diameter and axial thickness [m].
      mass: [kg].
    """

    family: str
    held: str
    fixture: str
    size: float
    section: str = "round"
    prongs: tuple = ((0.0, 0.0),)
    prong_len: float = PEG_LEN
    housing: tuple = ()
    outer: float = 0.0
    thickness: float = 0.0
    mass: float = 0.05

    @property
    def yaw_matters(self) -> bool:
        """Whether the part fits its fixture at one yaw only (square pegs, plugs): these get a yaw
        error in the goal and a grasp that also yields about the tool axis."""
        return self.section == "square" or len(self.prongs) > 1

    @property
    def gyration(self) -> float:
        """Radius of gyration about the tool axis [m] (0 for a slender peg), for the grasp's inertia."""
        if self.held == "ring":
            return math.sqrt((self.outer ** 2 + self.size ** 2) / 8)
        if self.housing:
            return math.hypot(self.housing[0], self.housing[1]) / math.sqrt(3)
        return 0.0


_PLUG_HOUSING = 0.015
PARTS: dict[str, PartSpec] = {
    **{f"cyl{d}": PartSpec("peg", "prongs", "bore", d / 1000) for d in (8, 12, 16)},
    **{f"sq{d}": PartSpec("peg", "prongs", "plate", d / 1000, section="square") for d in (8, 12, 16)},
    **{f"gear{d}": PartSpec("peg", "ring", "shaft", 0.010, outer=d / 1000, thickness=0.010, mass=m)
       for d, m in ((20, 0.01), (40, 0.03), (60, 0.07))},
    "plug2": PartSpec("plug", "prongs", "plate", 0.005, prongs=((-0.0095, 0.0), (0.0095, 0.0)), prong_len=0.022,
                      housing=(0.018, 0.010, _PLUG_HOUSING), mass=0.06),
    "plug3": PartSpec("plug", "prongs", "plate", 0.005, prongs=((-0.0095, -0.004), (0.0095, -0.004), (0.0, 0.008)),
                      prong_len=0.022, housing=(0.018, 0.014, _PLUG_HOUSING), mass=0.08),
    "bearing": PartSpec("car", "ring", "shaft", 0.030, outer=0.050, thickness=0.015, mass=0.15),
    "disc": PartSpec("car", "ring", "shaft", 0.060, outer=0.120, thickness=0.008, mass=0.30),
}


# ------------------------------------------------------------------------------------------------
# Placement: a box or mesh given in a local frame, put into its body
# ------------------------------------------------------------------------------------------------
def _mul(q1, q2) -> list:
    q = np.zeros(4)
    mujoco.mju_mulQuat(q, np.asarray(q1, float), np.asarray(q2, float))
    return q.tolist()


def _yaw(th: float) -> list:
    return [math.cos(th / 2), 0.0, 0.0, math.sin(th / 2)]


def fixture_frame(pos, quat):
    """Identity placement: the fixture's geoms are given in its own frame."""
    return list(pos), list(quat)


def tip_frame(tip_z: float):
    """Placement of the tip frame (z up from the tip) into the part's body, whose z axis (the tool's)
    points down with the tip at ``tip_z``: half a turn about x, then ``tip_z`` along the body's z."""
    def place(pos, quat):
        return [pos[0], -pos[1], tip_z - pos[2]], _mul([0.0, 1.0, 0.0, 0.0], quat)
    return place


def mirrored(place):
    """``place`` after a mirror through z = 0 (a bore whose lead-in faces down). Boxes are symmetric,
    so the mirror of a box at ``(x, y, z)`` turned ``q = (w, a, b, c)`` is the box at ``(x, y, -z)``
    turned ``(w, -a, -b, c)``."""
    return lambda pos, quat: place([pos[0], pos[1], -pos[2]], [quat[0], -quat[1], -quat[2], quat[3]])


def _box(body, place, half, pos, quat=(1.0, 0.0, 0.0, 0.0), **kw):
    p, q = place(pos, quat)
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=p, quat=q, **kw)


# ------------------------------------------------------------------------------------------------
# Building blocks
# ------------------------------------------------------------------------------------------------
def prism_vertices(corner_radius: float, length: float, faces: int, angle0: float = 0.0,
                   tip_inset: float = PEG_CHAMFER, chamfer: float = PEG_CHAMFER) -> np.ndarray:
    """``(3 faces, 3)`` vertices of a chamfered prism, z up from its tip: corners on the circle
    ``corner_radius`` (the first at ``angle0``) from ``length`` down to ``chamfer`` above the tip, the
    tip face's corners ``tip_inset`` closer to the axis."""
    a = angle0 + 2 * math.pi * np.arange(faces) / faces
    ring = lambda rad, z: np.stack([rad * np.cos(a), rad * np.sin(a), np.full(faces, z)], -1)  # noqa: E731
    return np.concatenate([ring(corner_radius, length), ring(corner_radius, chamfer), ring(corner_radius - tip_inset, 0.0)])


def round_prism(diameter: float, length: float) -> np.ndarray:
    """A round peg (``2 HOLE_FACES`` sides, corners on the diameter's circle, so it fits a round
    bore at any yaw)."""
    return prism_vertices(diameter / 2, length, 2 * HOLE_FACES)


def square_prism(side: float, length: float) -> np.ndarray:
    """A square peg with axis-aligned faces, its tip ``PEG_CHAMFER`` narrower on every side."""
    return prism_vertices(side / math.sqrt(2), length, 4, math.pi / 4, tip_inset=PEG_CHAMFER * math.sqrt(2))


def add_bore(body, place, radius: float, half_t: float, depth: float, centre=(0.0, 0.0), **kw) -> None:
    """A round bore of ``HOLE_FACES`` boxes in a local frame with its opening at z = 0 and its wall
    down to ``-depth``: each box's inner face tangent to the circle ``radius`` about ``centre``, radial
    thickness ``2 half_t``, a 45 deg ``CHAMFER`` at the opening (a box turned about each face's edge)."""
    c = CHAMFER
    x0, y0 = centre
    for k in range(HOLE_FACES):
        th = 2 * math.pi * k / HOLE_FACES
        u = (math.cos(th), math.sin(th))
        for r, ht, z0, z1 in ((radius, half_t, -depth, -c), (radius + c, half_t - c / 2, -c, 0.0)):
            half_w = (r + 2 * ht) * math.tan(math.pi / HOLE_FACES)   # wide enough to close the polygon
            _box(body, place, (ht, half_w, (z1 - z0) / 2), (x0 + (r + ht) * u[0], y0 + (r + ht) * u[1], (z0 + z1) / 2),
                 _yaw(th), **kw)
        _chamfer_box(body, place, th, radius, (radius + c) * math.tan(math.pi / HOLE_FACES), centre, **kw)


def _chamfer_box(body, place, th: float, R: float, half_w: float, centre, **kw) -> None:
    """The lead-in of one face at yaw ``th`` of a hole of inscribed radius ``R``: a box turned 45 deg
    about the face's edge, its face from ``(R, -CHAMFER)`` to ``(R + CHAMFER, 0)`` (radial, z)."""
    c = CHAMFER
    s = c / math.sqrt(2.0)
    q = _mul(_yaw(th), [math.cos(math.pi / 8), 0.0, math.sin(math.pi / 8), 0.0])
    rc = R + c / 2 + s / math.sqrt(2.0)
    _box(body, place, (s, half_w, s), (centre[0] + rc * math.cos(th), centre[1] + rc * math.sin(th),
                                       -c / 2 - s / math.sqrt(2.0)), q, **kw)


def plate_rects(holes, half: float, extent: float) -> list[tuple[float, float, float, float]]:
    """Axis-aligned rectangles ``(x0, x1, y0, y1)`` that tile the square ``[-extent, extent]^2``
    less the square holes of half side ``half`` centred at ``holes (n, 2)`` (non-overlapping):
    slabs between the holes' x edges, each cut at the holes that span it."""
    xs = sorted({-extent, extent, *(x + s for x, _ in holes for s in (-half, half))})
    out = []
    for x0, x1 in zip(xs[:-1], xs[1:]):
        mid = (x0 + x1) / 2
        cuts = sorted((y - half, y + half) for x, y in holes if abs(mid - x) < half)
        y = -extent
        for lo, hi in cuts + [(extent, extent)]:
            if lo > y:
                out.append((x0, x1, y, lo))
            y = max(y, hi)
    return out


def add_plate(body, holes, half: float, depth: float, extent: float, **kw) -> None:
    """A plate (fixture frame, top at z = 0, ``extent`` half side) with square holes of half side
    ``half`` at ``holes (n, 2)``, ``depth`` deep, each with a 45 deg ``CHAMFER`` on its four edges."""
    c = CHAMFER
    for h, z0, z1 in ((half, -depth, -c), (half + c, -c, 0.0)):
        for x0, x1, y0, y1 in plate_rects(holes, h, extent):
            _box(body, fixture_frame, ((x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2),
                 ((x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2), **kw)
    for centre in holes:
        for k in range(4):
            _chamfer_box(body, fixture_frame, k * math.pi / 2, half, half + c, centre, **kw)

