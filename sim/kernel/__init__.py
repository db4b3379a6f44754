"""The simulator's compiled physics kernel, one file per part:

- ``layout``: the parameter vector P and the state vector X every part indexes;
- ``rotation``: quaternion and 3x3 helpers;
- ``vehicle``: rotors, drag, the rigid-body equations, the IMU's specific force;
- ``contacts``: Hunt-Crossley contacts with friction, contact episodes, the sub-step choice;
- ``autopilot``: the simulated autopilot's attitude controller (6), mixer and position controller (5);
- ``integrator``: one physics step (velocity-Verlet sub-steps) and a block of steps.

Everything is plain float64 arrays so numba can compile it; set ``NUMBA_DISABLE_JIT=1`` to run it as
ordinary Python. The compiled functions are cached on disk (``cache=True``).

numba's cache checks only the file a function is written in, not the files of the functions it calls:
a cached ``integrator.step`` would keep an old ``contacts.contact_forces`` compiled into it. So on
import the sources of this package are hashed; when the hash differs from the one recorded beside the
cache, every kernel file's time stamp is renewed, which makes numba recompile all of them once.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

_HERE = Path(__file__).resolve().parent
_STAMP = _HERE / "__pycache__" / "kernel-sources.sha256"


def _renew_stale_cache() -> None:
    files = sorted(p for p in _HERE.glob("*.py"))
    h = hashlib.sha256()
    for p in files:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    digest = h.hexdigest()
    try:
        if _STAMP.read_text().strip() == digest:
            return
    except OSError:
        pass
    try:
        for p in files:
            os.utime(p)  # a new time stamp: numba's cache index no longer matches, it recompiles
        _STAMP.parent.mkdir(exist_ok=True)
        _STAMP.write_text(digest + "\n")
    except OSError:
        return  # a read-only install: its sources do not change under its cache


_renew_stale_cache()
