"""A tactile map: the surfaces the vehicle has touched, in NED.

Each collision's estimated plane (point, normal) is merged into a known
surface when it lies on it (normal within ``merge_angle_deg`` or within the
collision's stated normal uncertainty, plane offset within ``merge_distance_m``,
and within ``merge_radius_m`` of the surface's touches), else it starts a new one.

A surface's normal starts as the mean of its collisions' normals, which friction
tilts by up to atan(mu). Repeated touches refine it geometrically, independent of
friction: once its touch points span a plane (their in-plane spread above
``PLANE_MIN_SPREAD_M``, their scatter off it within ``PLANE_MAX_FIT_DEG`` of tilt, and
the plane within ``MERGE_MAX_TILT_DEG`` of the collisions' normals) the normal is that
plane's (the least-squares plane through the points, oriented like the impulse normals);
with two distinct points the normal is made perpendicular to the line between
them. Saved to and loaded from JSON.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from companion.core.frames import Vec3

MAP_SCHEMA_VERSION = 1
PLANE_MIN_SPREAD_M = 0.05  # touch points spread this far in two directions span a plane
# ... and lie on it closely enough that its tilt is known to this (rms off-plane / in-plane spread), and it
# agrees with the collisions' mean normal within MERGE_MAX_TILT_DEG (else the points are misplaced)
PLANE_MAX_FIT_DEG = 8.0
MERGE_MAX_TILT_DEG = 40.0  # a collision's stated normal uncertainty widens the merge tests up to this


@dataclass(slots=True)
class Surface:
    id: int
    point_ned: Vec3  # mean of the touch points, m
    normal_ned: Vec3  # mean unit normal (out of the surface)
    hits: int
    first_t_s: float
    last_t_s: float
    surface_class: str
    touches_ned: list[Vec3] = field(default_factory=list)
    normal_source: str = "impulse"  # impulse (mean of the collisions' normals) | line | points (geometric fit)
    impulse_normal_ned: Vec3 | None = None  # the mean of the collisions' normals (orientation of the fit)


class ContactMap:
    def __init__(self, merge_angle_deg: float = 15.0, merge_distance_m: float = 0.05,
                 merge_radius_m: float = 1.0) -> None:
        self.merge_cos = math.cos(math.radians(merge_angle_deg))
        self.merge_distance_m = merge_distance_m
        self.merge_radius_m = merge_radius_m
        self.surfaces: list[Surface] = []

    def add(self, t_s: float, point_ned: Vec3, normal_ned: Vec3, surface_class: str = "unknown",
            normal_uncertainty_deg: float | None = None) -> Surface:
        p = np.asarray(point_ned, dtype=float)
        n = np.asarray(normal_ned, dtype=float)
        n = n / np.linalg.norm(n)
        merge_cos = self.merge_cos
        tilt = 0.0  # how far the collision's normal may be off (and so the offset of far touches along it)
        if normal_uncertainty_deg is not None and math.isfinite(normal_uncertainty_deg):
            tilt = math.radians(min(MERGE_MAX_TILT_DEG, normal_uncertainty_deg))
            # two normals each within the uncertainty of the truth differ by up to twice it
            merge_cos = min(merge_cos, math.cos(min(math.radians(89.0), 2.0 * tilt)))
        for s in self.surfaces:
            sn = np.asarray(s.normal_ned)
            sp = np.asarray(s.point_ned)
            if float(sn @ n) < merge_cos:
                continue
            off = abs(float(sn @ (p - sp)))
            across = float(np.linalg.norm((p - sp) - float(sn @ (p - sp)) * sn))
            if s.normal_source != "points" and off > self.merge_distance_m + across * math.tan(tilt):
                continue
            if s.normal_source == "points" and off > self.merge_distance_m:
                continue
            near = min(float(np.linalg.norm(p - np.asarray(q))) for q in s.touches_ned)
            if near > self.merge_radius_m:
                continue
            k = s.hits
            newp = (sp * k + p) / (k + 1)
            imp = np.asarray(s.impulse_normal_ned if s.impulse_normal_ned is not None else s.normal_ned)
            newn = imp * k + n
            newn /= np.linalg.norm(newn)
            s.impulse_normal_ned = _v(newn)
            s.point_ned = _v(newp)
            s.hits = k + 1
            s.last_t_s = t_s
            s.touches_ned.append(_v(p))
            s.normal_ned, s.normal_source = _refined_normal(s.touches_ned, newn)
            if surface_class != "unknown":
                s.surface_class = surface_class
            return s
        s = Surface(len(self.surfaces), _v(p), _v(n), 1, t_s, t_s, surface_class, [_v(p)], "impulse", _v(n))
        self.surfaces.append(s)
        return s

    def nearest(self, point_ned: Vec3) -> tuple[Surface, float] | None:
        """The surface whose plane is nearest to a point, and the signed distance (>0: in free space)."""
        if not self.surfaces:
            return None
        p = np.asarray(point_ned, dtype=float)
        best = min(self.surfaces, key=lambda s: abs(float(np.asarray(s.normal_ned) @ (p - np.asarray(s.point_ned)))))
        d = float(np.asarray(best.normal_ned) @ (p - np.asarray(best.point_ned)))
        return best, d

    def within(self, point_ned: Vec3, radius_m: float) -> list[Surface]:
        p = np.asarray(point_ned, dtype=float)
        return [s for s in self.surfaces
                if min(float(np.linalg.norm(p - np.asarray(q))) for q in s.touches_ned) <= radius_m]

    def to_dict(self) -> dict[str, object]:
        return {"v": MAP_SCHEMA_VERSION, "surfaces": [asdict(s) for s in self.surfaces]}

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, path: Path) -> ContactMap:
        d = json.loads(path.read_text())
        if d.get("v") != MAP_SCHEMA_VERSION:
            raise ValueError(f"{path}: unsupported contact map version {d.get('v')!r}")
        cm = cls()
        for s in d["surfaces"]:
            cm.surfaces.append(Surface(
                id=int(s["id"]), point_ned=tuple(s["point_ned"]), normal_ned=tuple(s["normal_ned"]),
                hits=int(s["hits"]), first_t_s=float(s["first_t_s"]), last_t_s=float(s["last_t_s"]),
                surface_class=str(s["surface_class"]),
                touches_ned=[tuple(q) for q in s["touches_ned"]],
                normal_source=str(s.get("normal_source", "impulse")),
                impulse_normal_ned=tuple(s["impulse_normal_ned"]) if s.get("impulse_normal_ned") else None))
        return cm


def _refined_normal(touches: list[Vec3], impulse_normal: np.ndarray) -> tuple[Vec3, str]:
    """The surface normal from its touch points where they decide it, else the impulse normals' mean.

    Returns the normal (oriented like ``impulse_normal``) and its source: ``points`` (a plane fit),
    ``line`` (two or more points on a line: the normal perpendicular to it) or ``impulse``."""
    P = np.asarray(touches, dtype=float)
    if P.shape[0] < 2:
        return _v(impulse_normal), "impulse"
    C = P - P.mean(axis=0)
    _, sv, vt = np.linalg.svd(C, full_matrices=False)
    rms_off = sv[2] / math.sqrt(P.shape[0]) if sv.shape[0] > 2 else 0.0
    spread = sv[1] / math.sqrt(P.shape[0])
    if P.shape[0] >= 3 and spread >= PLANE_MIN_SPREAD_M \
            and math.degrees(math.atan2(rms_off, spread)) <= PLANE_MAX_FIT_DEG:
        n = vt[2]
        if float(n @ impulse_normal) < 0.0:
            n = -n
        if float(n @ impulse_normal) >= math.cos(math.radians(MERGE_MAX_TILT_DEG)):
            return _v(n), "points"
    if sv[0] / math.sqrt(P.shape[0]) >= PLANE_MIN_SPREAD_M:
        d = vt[0]  # the line the points lie on: the normal has no component along it
        n = impulse_normal - float(impulse_normal @ d) * d
        return _v(n / float(np.linalg.norm(n))), "line"
    return _v(impulse_normal), "impulse"


def _v(a: np.ndarray) -> Vec3:
    return (float(a[0]), float(a[1]), float(a[2]))
