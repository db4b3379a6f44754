"""Pre-drawn noise the compiled kernel reads, so that one compiled call can span many IMU samples and
position-loop ticks: the draws are the same numbers, in the same order, as drawing from the generator
at each use.

A *source* is one seeded generator's standard normal draws: a *stream* (the generator's output in
order, drawn ahead by the simulator in Python) and a *window* of ``WINDOW_ROWS`` 3-vectors refilled
from the stream whenever a row is asked for and none is left (what a block of draws served one row
at a time does). A consumer takes either a run of numbers straight from the stream (the attitude
loop's noise of a block of steps) or rows from the window (the IMU's and the estimate's noise); the
generator's output is one sequence whatever the sizes it is drawn in, so drawing ahead changes
nothing. The read positions live in the source's header, so the kernel and the simulator share them.

The functions are ``register_jitable``: compiled into the kernel, plain Python for the simulator.
"""

from __future__ import annotations

import numpy as np
from numba.extending import register_jitable

WINDOW_ROWS = 4096  # 3-vectors per window refill
WINDOW_LEN = 3 * WINDOW_ROWS
STREAM_LEN = 4 * WINDOW_LEN  # normals the stream holds when topped up

# ---- a source's layout: header, stream, window
N_READ = 0  # next unread number of the stream
N_END = 1  # end of the stream's valid numbers
N_ROW = 2  # next unread row of the window
N_HEADER_LEN = 3
N_STREAM = N_HEADER_LEN
N_WINDOW = N_STREAM + STREAM_LEN
SOURCE_LEN = N_WINDOW + WINDOW_LEN


@register_jitable
def available(src: np.ndarray) -> int:
    """Numbers of the stream not read yet."""
    return int(src[N_END]) - int(src[N_READ])


@register_jitable
def take(src: np.ndarray, n: int) -> np.ndarray:
    """The stream's next ``n`` numbers (a view; the caller checked :func:`available`)."""
    r = int(src[N_READ])
    src[N_READ] = r + n
    return src[N_STREAM + r : N_STREAM + r + n]


@register_jitable
def refill_window(src: np.ndarray) -> None:
    """The window's ``WINDOW_ROWS`` rows anew from the stream."""
    src[N_WINDOW : N_WINDOW + WINDOW_LEN] = take(src, WINDOW_LEN)
    src[N_ROW] = 0


@register_jitable
def window_need(src: np.ndarray, rows: int) -> int:
    """Stream numbers that taking ``rows`` rows from the window may consume (a refill, or none)."""
    return WINDOW_LEN if int(src[N_ROW]) + rows > WINDOW_ROWS else 0


@register_jitable
def window_rows(src: np.ndarray, rows: int, out: np.ndarray) -> None:
    """The window's next ``rows`` rows into ``out[:rows]``, refilling it from the stream when it runs out."""
    for j in range(rows):
        i = int(src[N_ROW])
        if i >= WINDOW_ROWS:
            refill_window(src)
            i = 0
        o = N_WINDOW + 3 * i
        out[j, 0] = src[o]
        out[j, 1] = src[o + 1]
        out[j, 2] = src[o + 2]
        src[N_ROW] = i + 1
