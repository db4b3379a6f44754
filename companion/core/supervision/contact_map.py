"""A tactile map: the surfaces the vehicle has touched, in NED.

Each collision's estimated plane (point, normal) is merged into a known
surface when it lies on it (normal within ``merge_angle_deg``, plane offset
within ``merge_distance_m``, and within ``merge_radius_m`` of the surface's
touches), else it starts a new one. Saved to and loaded from JSON.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from companion.core.frames import Vec3

MAP_SCHEMA_VERSION = 1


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


class ContactMap:
    def __init__(self, merge_angle_deg: float = 15.0, merge_distance_m: float = 0.05,
                 merge_radius_m: float = 1.0) -> None:
        self.merge_cos = math.cos(math.radians(merge_angle_deg))
        self.merge_distance_m = merge_distance_m
        self.merge_radius_m = merge_radius_m
        self.surfaces: list[Surface] = []

    def add(self, t_s: float, point_ned: Vec3, normal_ned: Vec3, surface_class: str = "unknown") -> Surface:
        p = np.asarray(point_ned, dtype=float)
        n = np.asarray(normal_ned, dtype=float)
        n = n / np.linalg.norm(n)
        for s in self.surfaces:
            sn = np.asarray(s.normal_ned)
            sp = np.asarray(s.point_ned)
            if float(sn @ n) < self.merge_cos:
                continue
            if abs(float(sn @ (p - sp))) > self.merge_distance_m:
                continue
            near = min(float(np.linalg.norm(p - np.asarray(q))) for q in s.touches_ned)
            if near > self.merge_radius_m:
                continue
            k = s.hits
            newp = (sp * k + p) / (k + 1)
            newn = sn * k + n
            newn /= np.linalg.norm(newn)
            s.point_ned = _v(newp)
            s.normal_ned = _v(newn)
            s.hits = k + 1
            s.last_t_s = t_s
            s.touches_ned.append(_v(p))
            if surface_class != "unknown":
                s.surface_class = surface_class
            return s
        s = Surface(len(self.surfaces), _v(p), _v(n), 1, t_s, t_s, surface_class, [_v(p)])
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
                touches_ned=[tuple(q) for q in s["touches_ned"]]))
        return cm


def _v(a: np.ndarray) -> Vec3:
    return (float(a[0]), float(a[1]), float(a[2]))
