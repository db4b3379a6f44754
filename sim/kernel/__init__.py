"""The simulator's compiled physics kernel, one file per part:

- ``layout``: the parameter vector P and the state vector X every part indexes;
- ``rotation``: quaternion and 3x3 helpers;
- ``vehicle``: rotors, drag, the rigid-body equations, the IMU's specific force;
- ``contacts``: Hunt-Crossley contacts with friction, contact episodes, the sub-step choice;
- ``autopilot``: the simulated autopilot's attitude controller (6), mixer and position controller (5), and
  the position loop's tick;
- ``reference``: the waypoint reference of MISSION mode;
- ``sensors``: the IMU sample and the autopilot's estimate; ``noise``: the pre-drawn noise they take;
- ``integrator``: one physics step (velocity-Verlet sub-steps) and a run of blocks of steps.

Everything is plain float64 arrays so numba can compile it; set ``NUMBA_DISABLE_JIT=1`` to run it as
ordinary Python. The compiled functions are cached on disk (``cache=True``).

numba's cache checks only the file a function is written in, not the files of the functions it calls:
a cached ``integrator.run`` would keep an old ``contacts.contact_forces`` compiled into it. So on
import the sources of this package are hashed together; when the hash differs from the one recorded
beside the cache, every kernel function's cache is flushed and compiles afresh once (~20 s).
"""

from __future__ import annotations

import contextlib
import hashlib
from pathlib import Path
from types import ModuleType

from sim.kernel import autopilot, contacts, integrator, layout, noise, packing, reference, rotation, sensors, vehicle

_HERE = Path(__file__).resolve().parent
_STAMP_NAME = "kernel-sources.sha256"


def _sources_digest() -> str:
    h = hashlib.sha256()
    for p in sorted(_HERE.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _flush_stale_caches(modules: tuple[ModuleType, ...]) -> None:
    caches = [d._cache for m in modules for d in vars(m).values()
              if getattr(d, "_cache", None) is not None and getattr(d, "py_func", None) is not None
              and d.py_func.__module__ == m.__name__]
    if not caches:
        return
    stamp = Path(caches[0].cache_path) / _STAMP_NAME
    digest = _sources_digest()
    try:
        if stamp.read_text().strip() == digest:
            return
    except OSError:
        pass
    for c in caches:
        c.flush()
    with contextlib.suppress(OSError):  # an unwritable cache: numba does not save there either
        stamp.write_text(digest + "\n")


_flush_stale_caches((autopilot, contacts, integrator, layout, noise, packing, reference, rotation, sensors, vehicle))
