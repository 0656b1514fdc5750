"""Slow, obviously-correct references for the Prophesee decoders, and tiny encoders.

The decoders take the binary part of a file (the bytes after the ``%`` header and, for DAT, the
two type/size bytes) and walk it one word at a time with plain Python integers. They follow the
conventions of ``pcaflow.datasets.formats.prophesee_kernels`` (drop and count events that come before a
time base / row / vector base; a time counter that steps back by more than half its range has
wrapped). They return a :class:`Decoded` with the byte offset (relative to the start of ``data``)
of the word behind each event, and the first error, if any, as ``(relative byte offset, reason)``.

The encoders write EVT 2.0, EVT 3.0 and DAT bytes from known events, for round-trip tests.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class Decoded:
    t: list[int] = dataclasses.field(default_factory=list)
    x: list[int] = dataclasses.field(default_factory=list)
    y: list[int] = dataclasses.field(default_factory=list)
    p: list[int] = dataclasses.field(default_factory=list)
    off: list[int] = dataclasses.field(default_factory=list)
    skipped: dict[str, int] = dataclasses.field(default_factory=dict)
    error: tuple[int, str] | None = None

    def add(self, t, x, y, p, off):
        self.t.append(t)
        self.x.append(x)
        self.y.append(y)
        self.p.append(p)
        self.off.append(off)

    def count(self, name, k=1):
        self.skipped[name] = self.skipped.get(name, 0) + k


def _words(data: bytes, size: int, out: Decoded):
    """(relative offset, little-endian word) pairs; a partial last word is an error."""
    whole = len(data) - len(data) % size
    for off in range(0, whole, size):
        yield off, int.from_bytes(data[off:off + size], "little")
    if whole != len(data):
        out.error = (whole, "partial")


def decode_evt2(data: bytes) -> Decoded:
    out = Decoded(skipped={"ext_trigger": 0, "others": 0, "continued": 0, "before_time_high": 0})
    time_high = None
    wraps = 0
    for off, w in _words(data, 4, out):
        kind = w >> 28
        if kind in (0, 1):
            if time_high is None:
                out.count("before_time_high")
                continue
            t = wraps * 2**34 + time_high * 64 + ((w >> 22) & 63)
            x = (w >> 11) & 2047
            y = w & 2047
            out.add(t, x, y, +1 if kind == 1 else -1, off)
        elif kind == 8:
            new = w & (2**28 - 1)
            if time_high is not None and time_high - new > 2**27:
                wraps += 1
            time_high = new
        elif kind == 0xA:
            out.count("ext_trigger")
        elif kind == 0xE:
            out.count("others")
        elif kind == 0xF:
            out.count("continued")
        else:
            out.error = (off, "reserved")
            return out
    return out


def decode_evt3(data: bytes) -> Decoded:
    names = ["ext_trigger", "others", "continued_4", "continued_12", "before_time_high",
             "before_addr_y", "before_vect_base_x"]
    out = Decoded(skipped={k: 0 for k in names})
    time_high = None
    time_low = 0
    wraps = 0
    y = None
    base_x = None
    polarity = 0
    for off, w in _words(data, 2, out):
        kind = w >> 12
        if kind == 0x0:
            y = w & 2047
        elif kind == 0x2:
            if time_high is None:
                out.count("before_time_high")
            elif y is None:
                out.count("before_addr_y")
            else:
                t = wraps * 2**24 + time_high * 4096 + time_low
                out.add(t, w & 2047, y, +1 if (w >> 11) & 1 else -1, off)
        elif kind == 0x3:
            base_x = w & 2047
            polarity = (w >> 11) & 1
        elif kind in (0x4, 0x5):
            n = 12 if kind == 0x4 else 8
            valid = [k for k in range(n) if (w >> k) & 1]
            if time_high is None:
                out.count("before_time_high", len(valid))
            elif y is None:
                out.count("before_addr_y", len(valid))
            elif base_x is None:
                out.count("before_vect_base_x", len(valid))
            else:
                t = wraps * 2**24 + time_high * 4096 + time_low
                for k in valid:
                    out.add(t, min(base_x + k, 65535), y, +1 if polarity else -1, off)
            if base_x is not None:
                base_x += n
        elif kind == 0x6:
            time_low = w & 4095
        elif kind == 0x8:
            new = w & 4095
            if time_high is not None and time_high - new > 2048:
                wraps += 1
            time_high = new
        elif kind == 0x7:
            out.count("continued_4")
        elif kind == 0xA:
            out.count("ext_trigger")
        elif kind == 0xE:
            out.count("others")
        elif kind == 0xF:
            out.count("continued_12")
        else:
            out.error = (off, "reserved")
            return out
    return out


def decode_dat(data: bytes) -> Decoded:
    out = Decoded()
    last = None
    wraps = 0
    for off, r in _words(data, 8, out):
        ts = r & 0xFFFFFFFF
        packed = r >> 32
        pol = packed >> 28
        if pol > 1:
            out.error = (off, "polarity")
            return out
        if last is not None and last - ts > 2**31:
            wraps += 1
        last = ts
        x, y = packed & 0x3FFF, (packed >> 14) & 0x3FFF
        out.add(wraps * 2**32 + ts, x, y, +1 if pol else -1, off)
    return out


DECODERS = {"evt2": decode_evt2, "evt3": decode_evt3, "dat": decode_dat}


# -- encoders -------------------------------------------------------------------------------
def raw_header(encoding: str, width: int | None = None, height: int | None = None,
               style: str = "evt") -> bytes:
    """A ``.raw`` header: ``style`` "evt" (``% evt 3.0`` + ``% geometry``) or "format"."""
    lines = ["% Date 2024-01-01 00:00:00"]
    if style == "format":
        fmt = {"evt2": "EVT2", "evt3": "EVT3"}[encoding]
        if width is not None:
            fmt += f";height={height};width={width}"
        lines.append(f"% format {fmt}")
    else:
        lines.append(f"% evt {'3.0' if encoding == 'evt3' else '2.0'}")
        if width is not None:
            lines.append(f"% geometry {width}x{height}")
    lines += ["% plugin_name synthetic", "% end"]
    return ("\n".join(lines) + "\n").encode()


def dat_header(width: int | None = None, height: int | None = None, version: int = 2,
               event_type: int = 0x0C) -> bytes:
    lines = ["% Data file containing CD events", "% Date 2024-01-01 00:00:00",
             f"% Version {version}"]
    if width is not None:
        lines += [f"% Width {width}", f"% Height {height}"]
    head = ("\n".join(lines) + "\n").encode()
    return head + (bytes([event_type, 8]) if version >= 2 else b"")


def encode_dat(t, x, y, p) -> bytes:
    """8-byte records; ``t`` (us) is stored modulo 2**32."""
    out = bytearray()
    for ti, xi, yi, pi in zip(t, x, y, p):
        packed = (int(xi) & 0x3FFF) | ((int(yi) & 0x3FFF) << 14) | ((1 if pi > 0 else 0) << 28)
        out += (int(ti) % 2**32).to_bytes(4, "little") + packed.to_bytes(4, "little")
    return bytes(out)


def encode_evt2(t, x, y, p, rng: np.random.Generator | None = None, extra_rate: float = 0.0):
    """EVT 2.0 words; returns (bytes, skipped counts of the extra words inserted).

    A TIME_HIGH word precedes every change of ``t >> 6``; with ``rng``, EXT_TRIGGER, OTHERS and
    CONTINUED words are inserted at random with probability ``extra_rate`` per event.
    """
    words = []
    extra = {"ext_trigger": 0, "others": 0, "continued": 0}
    high = None
    for ti, xi, yi, pi in zip(t, x, y, p):
        ti = int(ti) % 2**34
        if ti >> 6 != high:
            high = ti >> 6
            words.append((0x8 << 28) | high)
        if rng is not None and rng.random() < extra_rate:
            kinds = [(0xA, "ext_trigger"), (0xE, "others"), (0xF, "continued")]
            kind, name = kinds[rng.integers(3)]
            words.append((kind << 28) | int(rng.integers(0, 2**28)))
            extra[name] += 1
        words.append(((1 if pi > 0 else 0) << 28) | ((ti & 63) << 22) | (int(xi) << 11) | int(yi))
    return b"".join(w.to_bytes(4, "little") for w in words), extra


def encode_evt3(t, x, y, p, rng: np.random.Generator, vector_rate: float = 0.7,
                extra_rate: float = 0.0):
    """EVT 3.0 words; returns (bytes, skipped counts of the extra words inserted).

    Runs of events with equal t, y, p and increasing x become VECT_BASE_X + VECT_12 / VECT_8
    words (chosen at random, with probability ``vector_rate``), other events EVT_ADDR_X words.
    TIME_HIGH / TIME_LOW / ADDR_Y words are written only when their value changes.
    """
    words = []
    extra = {"ext_trigger": 0, "others": 0, "continued_4": 0, "continued_12": 0}
    t = [int(v) % 2**24 for v in t]
    x, y, p = [int(v) for v in x], [int(v) for v in y], [1 if v > 0 else 0 for v in p]
    high = low = row = None
    i = 0
    while i < len(t):
        j = i + 1
        while (j < len(t) and (t[j], y[j], p[j]) == (t[i], y[i], p[i]) and x[j] > x[j - 1]
               and x[j] - x[i] < 64):
            j += 1
        if t[i] >> 12 != high:
            high = t[i] >> 12
            words.append((0x8 << 12) | high)
        if t[i] & 4095 != low:
            low = t[i] & 4095
            words.append((0x6 << 12) | low)
        if y[i] != row:
            row = y[i]
            words.append(row)
        if rng.random() < extra_rate:
            kind, name = [(0xA, "ext_trigger"), (0xE, "others"), (0x7, "continued_4"),
                          (0xF, "continued_12")][rng.integers(4)]
            words.append((kind << 12) | int(rng.integers(0, 4096)))
            extra[name] += 1
        if j - i >= 2 and rng.random() < vector_rate:
            words.append((0x3 << 12) | (p[i] << 11) | x[i])
            base = x[i]
            todo = set(x[i:j])
            while todo:
                n = 12 if rng.random() < 0.5 else 8
                mask = sum(1 << k for k in range(n) if base + k in todo)
                words.append(((0x4 if n == 12 else 0x5) << 12) | mask)
                todo -= {base + k for k in range(n)}
                base += n
        else:
            j = i + 1
            words.append((0x2 << 12) | (p[i] << 11) | x[i])
        i = j
    return b"".join(w.to_bytes(2, "little") for w in words), extra


def random_events(rng: np.random.Generator, n: int, width: int, height: int, max_gap_us: int,
                  t0: int = 0):
    """Bursts of events (same t, y, p, increasing x) with random gaps below ``max_gap_us``.

    Returns int64 t, x, y and +1/-1 p arrays; ``t`` is non-decreasing from ``t0``.
    """
    t, x, y, p = [], [], [], []
    now = t0
    while len(t) < n:
        r = rng.random()
        if r >= 0.3:
            now += int(rng.integers(1, 50)) if r < 0.9 else int(rng.integers(1, max_gap_us))
        row, pol = int(rng.integers(height)), int(rng.choice([-1, 1]))
        k = int(rng.integers(1, 20))
        start = int(rng.integers(0, max(1, width - 40)))
        cols = np.unique(rng.integers(start, min(width, start + 40), size=k))
        for c in cols:
            t.append(now)
            x.append(int(c))
            y.append(row)
            p.append(pol)
    return (np.array(t[:n], np.int64), np.array(x[:n], np.int64), np.array(y[:n], np.int64),
            np.array(p[:n], np.int64))
