"""events.jsonl (the live schema), wrench.csv and summary.json of one replay; byte-identical for the
same log and options (no wall-clock stamps, sorted keys, fixed number formats)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.supervision.events import event_to_dict
from companion.replay.driver import ReplayResult

WRENCH_COLUMNS = ["t_s", "force_ned_x", "force_ned_y", "force_ned_z", "torque_ned_x", "torque_ned_y", "torque_ned_z"]


def _clean(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    return v


_ROW_FORMAT = "%.6f" + ",%.6g" * (len(WRENCH_COLUMNS) - 1) + "\n"  # t_s to the µs, the wrench to 6 digits
_CHUNK_ROWS = 20000  # rows per format call (bounded temporaries)


def format_wrench_rows(wrench: np.ndarray) -> str:
    """wrench.csv's rows: one printf-style format over whole blocks of rows (not a call per value)."""
    n = int(wrench.shape[0])
    flat = np.ascontiguousarray(wrench, dtype=float).reshape(n, len(WRENCH_COLUMNS))
    parts = []
    for i in range(0, n, _CHUNK_ROWS):
        blk = flat[i : i + _CHUNK_ROWS]
        parts.append((_ROW_FORMAT * blk.shape[0]) % tuple(blk.ravel().tolist()))
    return "".join(parts)


def write_outputs(res: ReplayResult, out_dir: Path, plot: bool = False) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "events.jsonl", out_dir / "wrench.csv", out_dir / "summary.json"]
    with paths[0].open("w") as f:
        for ev in res.events:
            f.write(json.dumps(event_to_dict(ev)) + "\n")
    paths[1].write_text(",".join(WRENCH_COLUMNS) + "\n" + format_wrench_rows(res.wrench))
    paths[2].write_text(json.dumps(_clean(res.summary), indent=2, sort_keys=True, allow_nan=False) + "\n")
    if plot and res.ok:
        from companion.replay.plot import plot_replay

        paths.append(plot_replay(res, out_dir / "replay.png"))
    return paths
