"""``.tlog`` recording: each frame preceded by its 8-byte big-endian timestamp (us since the Unix epoch).

The owner chooses the timestamps: the simulator stamps on its own clock (Unix time at start +
simulated time), so a log recorded at ``--speed 4`` replays consistently with the frames' own
time fields; the daemon stamps on the wall clock.
Files go to disk from a writer thread fed by a bounded queue, so the event loop never
blocks on the disk.
"""

from __future__ import annotations

import logging
import queue
import struct
import threading
from pathlib import Path

log = logging.getLogger(__name__)

_TS = struct.Struct(">Q")
QUEUE_BATCHES = 4096  # bounded; at one batch per loop wakeup this is seconds of slack


class TlogWriter:
    """Collects frames into batches; a thread appends each batch to the file."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.frames_written = 0
        self.batches_dropped = 0  # queue full (the disk stalled for seconds): counted, never blocks
        self._batch = bytearray()
        self._batch_frames = 0
        self._queue: queue.Queue[bytes | None] = queue.Queue(maxsize=QUEUE_BATCHES)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = path.open("wb")
        self._thread = threading.Thread(target=self._run, name="tlog-writer", daemon=True)
        self._thread.start()
        self._closed = False

    def record(self, t_unix_us: int, frame: bytes | bytearray) -> None:
        self._batch += _TS.pack(t_unix_us)
        self._batch += frame
        self._batch_frames += 1

    def flush(self) -> None:
        """Hand the current batch to the writer thread."""
        if not self._batch:
            return
        data = bytes(self._batch)
        n = self._batch_frames
        self._batch.clear()
        self._batch_frames = 0
        try:
            self._queue.put_nowait(data)
            self.frames_written += n
        except queue.Full:
            self.batches_dropped += 1

    def close(self) -> None:
        """Flush and close; safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        self.flush()
        self._queue.put(None)
        self._thread.join(timeout=10.0)
        if self.batches_dropped:
            log.warning("tlog %s: %d batches dropped (disk too slow)", self.path, self.batches_dropped)

    def _run(self) -> None:
        f = self._file
        try:
            while True:
                item = self._queue.get()
                if item is None:
                    break
                f.write(item)
        finally:
            f.close()
