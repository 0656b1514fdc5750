"""numba decoders of Prophesee event streams: EVT 2.0 and EVT 3.0 words, DAT records.

Each kernel decodes one block of words into pre-allocated output arrays, starting at output
index ``n0``, and updates an explicit decoder state (:func:`new_state`) and skipped-word counts
(:data:`SKIP_NAMES`) in place, so a file can be decoded block by block in bounded memory with
the same result for any block size. A kernel stops early when fewer than
:data:`MAX_EVENTS_PER_WORD` output slots are left; the caller then empties the output arrays and
calls again with the remaining words.

Every kernel returns ``(n, used, err)``: the output fill level, the number of words consumed, and
an error code (:data:`ERR_NONE`, or the reason word ``used`` could not be decoded).

Outputs per event: ``t`` int64 microseconds, ``x``, ``y`` uint16, ``p`` int8 (+1 / -1) and
``off`` int64, the absolute byte offset in the file of the word (record) that produced it.

Conventions (documented in ``docs/formats.md``): CD events seen before the first TIME_HIGH word
(EVT 2.0 / 3.0), before the first EVT_ADDR_Y (EVT 3.0), or vector events before the first
VECT_BASE_X (EVT 3.0) have no defined time or address: they are dropped and counted. A time
counter that goes backwards by more than half its range is a wrap-around (EVT 3.0: 24-bit time,
EVT 2.0: 34-bit, DAT: 32-bit); a smaller step back is passed through as decreasing time.
"""

from __future__ import annotations

import numpy as np

from pcaflow._jit import njit

# -- decoder state: one int64 array carried from block to block -----------------------------
ST_TIME_HIGH = 0     # last TIME_HIGH payload (DAT: last raw 32-bit timestamp)
ST_HAVE_TIME = 1     # 1 once a TIME_HIGH (DAT: a record) has been seen
ST_WRAPS = 2         # number of wrap-arounds of the time counter so far
ST_TIME_LOW = 3      # EVT 3.0: last EVT_TIME_LOW payload
ST_Y = 4             # EVT 3.0: current row, -1 before the first EVT_ADDR_Y
ST_BASE_X = 5        # EVT 3.0: next vector x, -1 before the first VECT_BASE_X
ST_POLARITY = 6      # EVT 3.0: polarity of vector events (0 / 1)
STATE_SIZE = 7

# -- skipped-word counts ----------------------------------------------------------------------
SK_EXT_TRIGGER = 0
SK_OTHERS = 1
SK_CONTINUED = 2         # EVT 2.0 CONTINUED, EVT 3.0 CONTINUED_4
SK_CONTINUED_12 = 3
SK_BEFORE_TIME_HIGH = 4  # CD events (not words) dropped for want of a time base
SK_BEFORE_ADDR_Y = 5     # EVT 3.0 CD events dropped for want of a row
SK_BEFORE_BASE_X = 6     # EVT 3.0 vector events dropped for want of a base x
N_SKIP = 7

#: Names of the skipped counts each encoding reports, by index.
SKIP_NAMES = {
    "evt2": {SK_EXT_TRIGGER: "ext_trigger", SK_OTHERS: "others", SK_CONTINUED: "continued",
             SK_BEFORE_TIME_HIGH: "before_time_high"},
    "evt3": {SK_EXT_TRIGGER: "ext_trigger", SK_OTHERS: "others", SK_CONTINUED: "continued_4",
             SK_CONTINUED_12: "continued_12", SK_BEFORE_TIME_HIGH: "before_time_high",
             SK_BEFORE_ADDR_Y: "before_addr_y", SK_BEFORE_BASE_X: "before_vect_base_x"},
    "dat": {},
}

# -- error codes ------------------------------------------------------------------------------
ERR_NONE = 0
ERR_RESERVED_TYPE = 1    # a word type the format reserves
ERR_POLARITY = 2         # DAT: polarity field neither 0 nor 1

#: The most events one word can produce (an EVT 3.0 VECT_12).
MAX_EVENTS_PER_WORD = 12

EVT2_TIME_BITS = 34      # 28-bit TIME_HIGH + 6 bits in each CD word
EVT3_TIME_BITS = 24      # 12-bit TIME_HIGH + 12-bit TIME_LOW
DAT_TIME_BITS = 32


def new_state() -> np.ndarray:
    """A fresh decoder state (no time base, no row, no vector base yet)."""
    state = np.zeros(STATE_SIZE, np.int64)
    state[ST_Y] = -1
    state[ST_BASE_X] = -1
    return state


@njit
def _evt2_kernel(words, base_byte, state, skipped, t_out, x_out, y_out, p_out, off_out, n0):
    """Decode EVT 2.0 32-bit words (type in bits 31-28).

    CD_OFF (0x0) / CD_ON (0x1): bits 27-22 time low 6 bits, 21-11 x, 10-0 y.
    EVT_TIME_HIGH (0x8): bits 27-0 time bits 33-6. EXT_TRIGGER (0xA), OTHERS (0xE) and
    CONTINUED (0xF) are counted and skipped; any other type is an error.
    """
    cap = t_out.shape[0]
    n = n0
    time_high = state[ST_TIME_HIGH]
    have_time = state[ST_HAVE_TIME]
    wraps = state[ST_WRAPS]
    half = np.int64(1) << 27
    err = ERR_NONE
    i = 0
    nw = words.shape[0]
    while i < nw:
        if n + MAX_EVENTS_PER_WORD > cap:
            break
        w = np.int64(words[i])
        kind = w >> 28
        if kind <= 1:
            if have_time == 0:
                skipped[SK_BEFORE_TIME_HIGH] += 1
            else:
                t_out[n] = (wraps << EVT2_TIME_BITS) | (time_high << 6) | ((w >> 22) & 0x3F)
                x_out[n] = (w >> 11) & 0x7FF
                y_out[n] = w & 0x7FF
                p_out[n] = 1 if kind == 1 else -1
                off_out[n] = base_byte + 4 * i
                n += 1
        elif kind == 0x8:
            new_high = w & 0xFFFFFFF
            if have_time != 0 and new_high < time_high and time_high - new_high > half:
                wraps += 1
            time_high = new_high
            have_time = 1
        elif kind == 0xA:
            skipped[SK_EXT_TRIGGER] += 1
        elif kind == 0xE:
            skipped[SK_OTHERS] += 1
        elif kind == 0xF:
            skipped[SK_CONTINUED] += 1
        else:
            err = ERR_RESERVED_TYPE
            break
        i += 1
    state[ST_TIME_HIGH] = time_high
    state[ST_HAVE_TIME] = have_time
    state[ST_WRAPS] = wraps
    return n, i, err


@njit
def _evt3_kernel(words, base_byte, state, skipped, t_out, x_out, y_out, p_out, off_out, n0):
    """Decode EVT 3.0 16-bit words (type in bits 15-12).

    EVT_ADDR_Y (0x0): bits 10-0 y. EVT_ADDR_X (0x2): bit 11 polarity, 10-0 x, one event.
    VECT_BASE_X (0x3): bit 11 polarity, 10-0 base x. VECT_12 (0x4) / VECT_8 (0x5): bits 11-0 /
    7-0 valid mask, bit k is an event at base x + k; base x then advances by 12 / 8.
    EVT_TIME_LOW (0x6) / EVT_TIME_HIGH (0x8): bits 11-0 of the 24-bit time base.
    CONTINUED_4 (0x7), EXT_TRIGGER (0xA), OTHERS (0xE), CONTINUED_12 (0xF) are counted and
    skipped; any other type is an error.
    """
    cap = t_out.shape[0]
    n = n0
    time_high = state[ST_TIME_HIGH]
    have_time = state[ST_HAVE_TIME]
    wraps = state[ST_WRAPS]
    time_low = state[ST_TIME_LOW]
    y = state[ST_Y]
    base_x = state[ST_BASE_X]
    polarity = state[ST_POLARITY]
    err = ERR_NONE
    i = 0
    nw = words.shape[0]
    while i < nw:
        if n + MAX_EVENTS_PER_WORD > cap:
            break
        w = np.int64(words[i])
        kind = w >> 12
        if kind == 0x0:
            y = w & 0x7FF
        elif kind == 0x2:
            if have_time == 0:
                skipped[SK_BEFORE_TIME_HIGH] += 1
            elif y < 0:
                skipped[SK_BEFORE_ADDR_Y] += 1
            else:
                t_out[n] = (wraps << EVT3_TIME_BITS) | (time_high << 12) | time_low
                x_out[n] = w & 0x7FF
                y_out[n] = y
                p_out[n] = 1 if (w >> 11) & 1 else -1
                off_out[n] = base_byte + 2 * i
                n += 1
        elif kind == 0x3:
            base_x = w & 0x7FF
            polarity = (w >> 11) & 1
        elif kind == 0x4 or kind == 0x5:
            width = 12 if kind == 0x4 else 8
            mask = w & ((1 << width) - 1)
            if have_time == 0 or y < 0 or base_x < 0:
                count = 0
                for b in range(width):
                    count += (mask >> b) & 1
                if have_time == 0:
                    skipped[SK_BEFORE_TIME_HIGH] += count
                elif y < 0:
                    skipped[SK_BEFORE_ADDR_Y] += count
                else:
                    skipped[SK_BEFORE_BASE_X] += count
            else:
                t = (wraps << EVT3_TIME_BITS) | (time_high << 12) | time_low
                p = 1 if polarity else -1
                for b in range(width):
                    if (mask >> b) & 1:
                        t_out[n] = t
                        # base x can run past 2047 on corrupt input: saturate, stays off-sensor.
                        x_out[n] = min(base_x + b, 65535)
                        y_out[n] = y
                        p_out[n] = p
                        off_out[n] = base_byte + 2 * i
                        n += 1
            if base_x >= 0:
                base_x += width
        elif kind == 0x6:
            time_low = w & 0xFFF
        elif kind == 0x8:
            new_high = w & 0xFFF
            if have_time != 0 and new_high < time_high and time_high - new_high > 2048:
                wraps += 1
            time_high = new_high
            have_time = 1
        elif kind == 0x7:
            skipped[SK_CONTINUED] += 1
        elif kind == 0xA:
            skipped[SK_EXT_TRIGGER] += 1
        elif kind == 0xE:
            skipped[SK_OTHERS] += 1
        elif kind == 0xF:
            skipped[SK_CONTINUED_12] += 1
        else:
            err = ERR_RESERVED_TYPE
            break
        i += 1
    state[ST_TIME_HIGH] = time_high
    state[ST_HAVE_TIME] = have_time
    state[ST_WRAPS] = wraps
    state[ST_TIME_LOW] = time_low
    state[ST_Y] = y
    state[ST_BASE_X] = base_x
    state[ST_POLARITY] = polarity
    return n, i, err


@njit
def _dat_kernel(records, base_byte, state, skipped, t_out, x_out, y_out, p_out, off_out, n0):
    """Decode DAT 8-byte records read as little-endian uint64.

    Bits 31-0: timestamp in microseconds (wraps at 2**32); bits 45-32: x; 59-46: y;
    63-60: polarity, which must be 0 or 1.
    """
    cap = t_out.shape[0]
    n = n0
    last = state[ST_TIME_HIGH]
    have_time = state[ST_HAVE_TIME]
    wraps = state[ST_WRAPS]
    half = np.int64(1) << 31
    err = ERR_NONE
    i = 0
    nr = records.shape[0]
    while i < nr:
        if n + MAX_EVENTS_PER_WORD > cap:
            break
        r = records[i]
        ts = np.int64(r & np.uint64(0xFFFFFFFF))
        packed = np.int64(r >> np.uint64(32))
        pol = packed >> 28
        if pol > 1:
            err = ERR_POLARITY
            break
        if have_time != 0 and ts < last and last - ts > half:
            wraps += 1
        last = ts
        have_time = 1
        t_out[n] = (wraps << DAT_TIME_BITS) | ts
        x_out[n] = packed & 0x3FFF
        y_out[n] = (packed >> 14) & 0x3FFF
        p_out[n] = 1 if pol == 1 else -1
        off_out[n] = base_byte + 8 * i
        n += 1
        i += 1
    state[ST_TIME_HIGH] = last
    state[ST_HAVE_TIME] = have_time
    state[ST_WRAPS] = wraps
    return n, i, err


#: Kernel, word dtype (little-endian) and word size in bytes, by encoding name.
DECODERS = {
    "evt2": (_evt2_kernel, np.dtype("<u4")),
    "evt3": (_evt3_kernel, np.dtype("<u2")),
    "dat": (_dat_kernel, np.dtype("<u8")),
}
