"""Collision isolation, paper (19) in docs/THEORY.md's form.

A single contact force ``f`` (body axes) at ``r_c`` produces ``m = r_c x f``;
the points that satisfy it lie on the line ``r(a) = (f x m)/|f|^2 + a f``. The
force points into the body, so the contact is where the line ENTERS the convex
hull ``{x : A x <= b}``: the smallest ``a`` of the intersection.

A face the force grazes (its line of action nearly in the face's plane: more than
``GRAZING_FACE_DEG`` from the face's inward normal) cannot have transmitted it: a surface pushes
within its friction cone, and no bumper's friction reaches tan 60 deg. Where the line enters
through such a face, the entry is ill-conditioned (a millimetre of torque noise moves the
crossing of a face the line runs along by centimetres: a heavy quad's flat propeller plane, hit
from the side at a rim point), so the entry is taken through the faces the force can load, if that
point lies within ``GRAZING_TOLERANCE_M`` of the hull (the line passes an edge or vertex there),
and moved back onto the grazed faces it lies outside of.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.frames import FloatArray, Vec3
from companion.core.vehicle import ConvexHullModel

GRAZING_FACE_DEG = 60.0  # a face whose inward normal is farther than this from the force cannot transmit it
GRAZING_TOLERANCE_M = 0.02  # the entry through the loadable faces may lie this far outside the hull (noise)
_GRAZING_COS = math.cos(math.radians(GRAZING_FACE_DEG))


@dataclass(frozen=True, slots=True)
class Isolation:
    contact_point_b: Vec3  # m
    line_point_b: Vec3  # (f x m)/|f|^2, the line's point nearest the centre of mass
    direction_b: Vec3  # unit force direction
    miss_m: float  # 0 if the line meets the hull, else its distance to the hull (approximate)
    face: int  # index of the entry face (-1 when missed)


def isolate(force_b: Vec3 | FloatArray, torque_b: Vec3 | FloatArray, hull: ConvexHullModel) -> Isolation | None:
    """Entry point of the line of action into the hull, or None for a (near) zero force."""
    f = np.asarray(force_b, dtype=float)
    m = np.asarray(torque_b, dtype=float)
    ff = float(f @ f)
    if not (ff > 1e-18) or not np.all(np.isfinite(f)) or not np.all(np.isfinite(m)):
        return None
    p0 = np.cross(f, m) / ff
    d = f / math.sqrt(ff)
    A, b = hull.A, hull.b
    ad = A @ d
    slack = b - A @ p0
    lo, hi, entry_face = _entry(ad, slack, None)
    if lo <= hi and math.isfinite(lo):
        # -ad is the cosine between the force and the face's inward normal
        if -ad[entry_face] < _GRAZING_COS:
            loadable = -ad >= _GRAZING_COS
            if np.any(loadable):
                lo2, hi2, face2 = _entry(ad, slack, loadable)
                if lo2 <= hi2 and math.isfinite(lo2):
                    p2 = p0 + lo2 * d
                    over = A @ p2 - b
                    if float(np.max(over)) <= GRAZING_TOLERANCE_M:
                        # back onto the grazed faces it passes outside of (by the line's noise)
                        for i in np.flatnonzero(over > 0.0):
                            p2 = p2 - max(0.0, float(A[i] @ p2 - b[i])) * A[i]
                        return Isolation(_v(p2), _v(p0), _v(d), 0.0, face2)
        pc = p0 + lo * d
        return Isolation(_v(pc), _v(p0), _v(d), 0.0, entry_face)
    # The line misses the hull (noise, or a contact outside the model): take the point of the line
    # nearest the hull's vertices, projected onto the hull, and report how far the line passes.
    V = hull.vertices_b
    s = (V - p0) @ d
    closest_on_line = p0 + np.outer(s, d)
    dist = np.linalg.norm(V - closest_on_line, axis=1)
    j = int(np.argmin(dist))
    return Isolation(_v(V[j]), _v(p0), _v(d), float(dist[j]), -1)


def _entry(ad: FloatArray, slack: FloatArray, faces: np.ndarray | None) -> tuple[float, float, int]:
    """The line's parameter interval inside the half-spaces (all, or those where ``faces`` is set), and the
    face it enters through (-1: none)."""
    lo, hi = -math.inf, math.inf
    entry_face = -1
    for i in range(ad.shape[0]):
        if faces is not None and not faces[i]:
            continue
        if abs(ad[i]) < 1e-12:
            if slack[i] < 0:
                return math.inf, -math.inf, -1  # parallel and outside this face: no intersection
            continue
        t = slack[i] / ad[i]
        if ad[i] > 0:
            hi = min(hi, t)
        elif t > lo:
            lo, entry_face = t, i
    return lo, hi, entry_face


def _v(a: FloatArray) -> Vec3:
    return (float(a[0]), float(a[1]), float(a[2]))
