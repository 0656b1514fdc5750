"""Numba kernels that parse and format Event Camera Dataset ``events.txt`` lines.

One event a line: ``t x y p`` with ``t`` in seconds as a decimal (``1468940145.123456789``),
``x``, ``y`` non-negative integers and ``p`` 0/1 (-1 is accepted as 0). Timestamps are converted
to integer microseconds exactly from the digits (no float rounding): the 7th and later decimals
round half up. ``t`` has at most 12 integer digits (below 10**12 s, so ``t * 10**6`` never
overflows int64) and is not negative. Blank lines and lines starting with ``#`` are skipped.
"""

from __future__ import annotations

import numpy as np

from pcaflow._jit import njit

#: Status codes of :func:`_parse_lines_kernel`.
OK = 0
ERR_FIELD = 1        # a field is not a number
ERR_COUNT = 2        # fewer or more than 4 fields
ERR_POLARITY = 3     # polarity not 0, 1 or -1
ERR_RANGE = 4        # x or y over 65535, or t too large
ERR_FULL = 5         # output arrays full (internal: caller gives enough room)
ERR_NEGATIVE = 6     # t below zero

_SP, _TAB, _CR, _LF, _HASH = 32, 9, 13, 10, 35


@njit
def _parse_lines_kernel(buf, t_out, x_out, y_out, p_out):
    """Parse complete lines in ``buf`` (uint8). Returns (n_events, status, lines, err_line_pos).

    ``lines`` counts every line consumed (data, blank, comment) up to the error or the end;
    on error, ``err_line_pos`` is the byte offset of the start of the bad line in ``buf``.
    """
    n = 0
    i = 0
    end = buf.shape[0]
    lines = 0
    cap = t_out.shape[0]
    vals = np.zeros(3, np.int64)
    while i < end:
        line_start = i
        # skip leading blanks
        while i < end and (buf[i] == _SP or buf[i] == _TAB):
            i += 1
        if i >= end:
            break
        c = buf[i]
        if c == _LF or c == _CR or c == _HASH:
            while i < end and buf[i] != _LF:
                i += 1
            i += 1
            lines += 1
            continue
        if n >= cap:
            return n, ERR_FULL, lines, line_start
        # --- field 1: time in seconds, decimal ---
        neg = False
        if buf[i] == 45:  # '-'
            neg = True
            i += 1
        sec = np.int64(0)
        nd = 0
        while i < end and 48 <= buf[i] <= 57:
            if nd >= 12:  # a 13th digit: t * 10**6 could overflow int64
                return n, ERR_RANGE, lines, line_start
            sec = sec * 10 + (buf[i] - 48)
            i += 1
            nd += 1
        frac = np.int64(0)
        nf = 0
        round_up = False
        if i < end and buf[i] == 46:  # '.'
            i += 1
            while i < end and 48 <= buf[i] <= 57:
                if nf < 6:
                    frac = frac * 10 + (buf[i] - 48)
                elif nf == 6:
                    round_up = buf[i] >= 53
                nf += 1
                i += 1
        if nd == 0 and nf == 0:
            return n, ERR_FIELD, lines, line_start
        while nf < 6:
            frac *= 10
            nf += 1
        t = sec * 1000000 + frac + (1 if round_up else 0)
        if neg and t != 0:
            return n, ERR_NEGATIVE, lines, line_start
        # --- fields 2..4: integers ---
        for f in range(3):
            if i >= end or not (buf[i] == _SP or buf[i] == _TAB):
                return n, ERR_COUNT if (i >= end or buf[i] == _LF or buf[i] == _CR) else ERR_FIELD, lines, line_start
            while i < end and (buf[i] == _SP or buf[i] == _TAB):
                i += 1
            sgn = 1
            if i < end and buf[i] == 45 and f == 2:
                sgn = -1
                i += 1
            v = np.int64(0)
            k = 0
            while i < end and 48 <= buf[i] <= 57:
                if k > 6:
                    return n, ERR_RANGE, lines, line_start
                v = v * 10 + (buf[i] - 48)
                i += 1
                k += 1
            if k == 0:
                if i >= end or buf[i] == _LF or buf[i] == _CR:
                    return n, ERR_COUNT, lines, line_start
                return n, ERR_FIELD, lines, line_start
            vals[f] = sgn * v
        # trailing blanks, then end of line
        while i < end and (buf[i] == _SP or buf[i] == _TAB or buf[i] == _CR):
            i += 1
        if i < end and buf[i] != _LF:
            if 48 <= buf[i] <= 57 or buf[i] == 45:
                return n, ERR_COUNT, lines, line_start
            return n, ERR_FIELD, lines, line_start
        i += 1
        lines += 1
        if vals[0] > 65535 or vals[1] > 65535:
            return n, ERR_RANGE, lines - 1, line_start
        pv = vals[2]
        if pv == 1:
            p = 1
        elif pv == 0 or pv == -1:
            p = -1
        else:
            return n, ERR_POLARITY, lines - 1, line_start
        t_out[n] = t
        x_out[n] = vals[0]
        y_out[n] = vals[1]
        p_out[n] = p
        n += 1
    return n, OK, lines, end


@njit
def _put_uint(out, k, v, digits):
    """Write the decimal digits of ``v`` >= 0 at ``out[k:]``; returns the index after them."""
    nd = 0
    if v == 0:
        digits[0] = 48
        nd = 1
    while v > 0:
        digits[nd] = 48 + v % 10
        v //= 10
        nd += 1
    for q in range(nd - 1, -1, -1):
        out[k] = digits[q]
        k += 1
    return k


@njit
def _format_lines_kernel(t, x, y, p, out):
    """Format events as ``"%d.%06d000 %d %d %d\\n"`` lines into ``out`` (uint8); returns bytes used.

    ``out`` must hold 40 bytes per event. Polarity is written 0/1.
    """
    k = 0
    digits = np.empty(24, np.uint8)
    for j in range(t.shape[0]):
        tv = t[j]
        if tv < 0:
            out[k] = 45
            k += 1
            tv = -tv
        sec = tv // 1000000
        us = tv - sec * 1000000
        k = _put_uint(out, k, sec, digits)
        out[k] = 46
        k += 1
        div = 100000
        for q in range(6):
            out[k] = 48 + (us // div) % 10
            div //= 10
            k += 1
        for q in range(3):
            out[k] = 48
            k += 1
        out[k] = 32
        k = _put_uint(out, k + 1, np.int64(x[j]), digits)
        out[k] = 32
        k = _put_uint(out, k + 1, np.int64(y[j]), digits)
        out[k] = 32
        out[k + 1] = 49 if p[j] > 0 else 48
        out[k + 2] = 10
        k += 3
    return k


ERROR_TEXT = {
    ERR_FIELD: "expected a line 't x y p' (t in seconds, x y p integers), found a non-number",
    ERR_COUNT: "expected 4 fields 't x y p'",
    ERR_POLARITY: "polarity must be 0 or 1 (or -1)",
    ERR_RANGE: "value out of range (x, y must be below 65536; t at most 12 integer digits)",
    ERR_NEGATIVE: "timestamp is negative (event times must be >= 0 s)",
}
