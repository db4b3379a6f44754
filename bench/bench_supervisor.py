"""Benchmark the collision supervisor alone: ``Supervisor.step`` per 250 Hz airborne sample, this tree
against another checkout of the package measured in the same run (the baseline), with a digest of every
event and of the supervisor's slow state after each sample, so "faster, results unchanged" is checked in
the same run.

The stream (synthetic, seeded): hover in a slowly turning 1-3 m/s wind with a noisy ground velocity
(every 50th sample without one), a 1 N push held 3 s, two overlapping pushes, four short impacts, a
gently rocking attitude; a take-off at the start and a landing at the end. Each tree runs in its own
child process (one import per tree); rounds are interleaved and each tree's quietest round is kept.

    .venv/bin/python bench/bench_supervisor.py --old-tree /tmp/old   # /tmp/old: git archive <commit> | tar -x
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

_CHILD = r"""
import gc, hashlib, json, math, sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np
from companion.config.service import load_service_config
from companion.core.supervision.supervisor import Supervisor
n, seed, digest = int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
veh = load_service_config(None, []).vehicle_params()
mg, dt = veh.weight_n, 0.004
rng = np.random.default_rng(seed)
samples = []
vel = np.zeros(3)
t_land_s = n * dt - 4.0
for k in range(n):
    t = k * dt
    f = rng.normal(0, 0.05, 3)
    if t < 1.0:
        f[2] -= mg  # on the ground
        z = 0.0
    elif t < t_land_s:
        z = -min(2.0, t - 1.0)
    else:
        z = -max(0.0, 2.0 - (t - t_land_s))
        if z > -0.01:
            f[2] -= mg
    vel = 0.99 * vel + rng.normal(0, 0.02, 3)
    wind = np.array([2.0 + math.sin(0.05 * t), 1.0, 0.0]) + rng.normal(0, 0.3, 3)
    f += 0.1 * (wind - vel)
    if 20.0 < t < 23.0: f += (1.0, 0.0, 0.0)
    if 40.0 < t < 44.0: f += (0.0, -0.8, 0.3)
    if 42.0 < t < 43.0: f += (0.7, 0.0, 0.0)
    for t_hit_s in (30.0, 30.08, 55.0, 70.0):
        if t_hit_s <= t < t_hit_s + 1.5 * dt: f += rng.normal(0, 8.0, 3)
    ang = 0.1 * math.sin(0.3 * t)
    q = (math.cos(ang / 2), 0.6 * math.sin(ang / 2), 0.8 * math.sin(ang / 2), 0.0)
    v = tuple(float(x) for x in vel) if k % 50 else None
    samples.append((t, dt, tuple(float(x) for x in f), tuple(float(x) for x in rng.normal(0, 0.01, 3)), q,
                    (0.0, 0.0, z), v, t - 0.002))
sup = Supervisor(veh)
step = sup.step
h = hashlib.sha256()
ts = []
clock = time.perf_counter_ns
gc.disable()
for s in samples:
    a = clock()
    ev = step(*s)
    ts.append(clock() - a)
    if digest:
        for e in ev:
            h.update(repr(e).encode())
        h.update(repr((sup.aero.wind_ned, sup.aero.var_ned, sup.noise.f_c_n, sup.filters.f_slow,
                       sup.phase)).encode())
gc.enable()
ts = sorted(ts[500:])
print(json.dumps({"median_us": ts[len(ts) // 2] / 1e3, "p99_us": ts[int(0.99 * len(ts))] / 1e3,
                  "events": {str(k): c for k, c in sup.counters.items() if c},
                  "digest": h.hexdigest()[:16] if digest else None}))
"""


def _run(root: Path, n: int, seed: int, digest: bool) -> dict:
    out = subprocess.run([sys.executable, "-c", _CHILD, str(root), str(n), str(seed), "1" if digest else "0"],
                         capture_output=True, text=True, timeout=600, cwd=root,
                         env={**os.environ, "MAVLINK20": "1"})
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-800:])
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--old-tree", type=Path, required=True, help="a directory holding companion/ (the baseline)")
    ap.add_argument("--samples", type=int, default=20000, help="250 Hz samples per round (>= 20000: every phase)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    trees = [("current", REPO), ("old", args.old_tree.resolve())]
    best: dict[str, dict] = {}
    for _ in range(args.rounds):  # timing rounds: no digest work inside the loop
        for name, root in trees:
            r = _run(root, args.samples, args.seed, digest=False)
            if name not in best or r["median_us"] < best[name]["median_us"]:
                best[name] = r
    check = {name: _run(root, args.samples, args.seed, digest=True) for name, root in trees}
    print(f"machine: {platform.machine()}, {os.cpu_count()} cpus, python {platform.python_version()}, "
          f"load {os.getloadavg()[0]:.2f}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    print(f"Supervisor.step per 250 Hz sample, {args.samples} samples, best of {args.rounds} interleaved rounds")
    for name, _ in trees:
        print(f"  {name:8s} median {best[name]['median_us']:6.2f} us  p99 {best[name]['p99_us']:6.2f} us  "
              f"events {check[name]['events']}  digest {check[name]['digest']}")
    same = check["current"]["digest"] == check["old"]["digest"]
    print(f"  old / current: {best['old']['median_us'] / best['current']['median_us']:.2f}x; "
          f"events and state {'identical' if same else 'DIFFER'}")
    if not same:
        sys.exit(1)


if __name__ == "__main__":
    main()
