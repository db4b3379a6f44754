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

numba's CPU target, when it first loads (the first cached kernel call), imports ``numba.np.arraymath``,
whose module-level check for a BLAS imports scipy.linalg: 0.2-0.3 s of the simulator's start-up, for a
kernel that calls no BLAS. So that one check is answered here, before the kernel loads, by whether scipy
can be found at all (without importing it): ``numba.np.linalg.ensure_blas`` is swapped for that test while
``numba.np.arraymath`` is imported, then put back, so numba's linear algebra, when anything compiles it
later, checks scipy for real.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import sys
from pathlib import Path
from types import ModuleType


def _import_numba_arraymath_without_scipy_linalg() -> None:
    if "numba.np.arraymath" in sys.modules:
        return
    import numba.np.linalg as numba_linalg

    real = getattr(numba_linalg, "ensure_blas", None)
    if real is None:  # another numba: its own start, whatever it imports
        return

    def scipy_found() -> None:
        if importlib.util.find_spec("scipy") is None:
            raise ImportError("scipy is required for numba's linear algebra")

    numba_linalg.ensure_blas = scipy_found
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        numba_linalg.ensure_blas = real


_import_numba_arraymath_without_scipy_linalg()

from sim.kernel import autopilot, contacts, integrator, layout, noise, packing, reference, rotation, sensors, vehicle  # noqa: E402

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
