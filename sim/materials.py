"""Surface materials for Hunt-Crossley contact: F = k d^n + lambda d^n d', lambda = 1.5 alpha k.

Stiffness is the *effective* contact stiffness of a 5 cm polycarbonate bumper
against the surface (Hertz, textbook moduli; the table in docs/SIMULATOR.md, "Contacts"). None is softened:
the kernel sub-steps hard contacts down to ~20 us instead, so contact time,
peak force and impulse keep their physical values. Restitution e ~ 1 - alpha v.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Material:
    name: str
    k: float  # N/m^n
    alpha_s_m: float  # Hunt-Crossley damping, s/m
    mu: float  # Coulomb friction against the vehicle's bumpers and feet
    n: float = 1.5
    tangential_ratio: float = 1.0  # friction spring stiffness / linearised normal stiffness
    surface_class: str = "rigid"  # rigid | compliant | soft (the classifier's labels)
    description: str = ""


MATERIALS: dict[str, Material] = {
    m.name: m
    for m in (
        Material("steel", 8.2e8, 0.15, 0.3, surface_class="rigid", description="steel plate"),
        Material("polycarbonate", 4.1e8, 0.2, 0.35, surface_class="rigid",
                 description="rigid polycarbonate sheet (the paper's Fig. 8 wall); ~0.9 ms contacts"),
        Material("wood", 2.3e8, 0.3, 0.45, surface_class="rigid", description="wood across the grain"),
        Material("foam", 1.5e6, 0.9, 0.6, surface_class="compliant",
                 description="polystyrene foam block (the paper's experiment); ~9 ms contacts"),
        Material("human", 1.9e4, 1.2, 0.7, surface_class="soft",
                 description="soft tissue (ISO/TS 15066 body model); ~50 ms contacts"),
        Material("elastic", 4.1e8, 0.0, 0.0, surface_class="rigid",
                 description="lossless and frictionless (validation of the integrator only)"),
        Material("ground", 2.0e5, 3.0, 0.8, surface_class="rigid",
                 description="floor seen through compliant landing feet"),
    )
}


def material(name: str) -> Material:
    try:
        return MATERIALS[name]
    except KeyError:
        raise KeyError(f"unknown material {name!r}; known: {', '.join(sorted(MATERIALS))}") from None
