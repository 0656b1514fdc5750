"""numba decoders of jAER AEDAT 2.0 records and cAER AEDAT 3.1 polarity packets.

Both kernels decode into pre-allocated outputs from index ``n0`` and update an explicit decoder
state (:func:`new_state`) and counts (``CNT_*``) in place, so a file decodes block by block (AEDAT
2.0) or packet by packet (AEDAT 3.1) in bounded memory with the same result for any block size.

Outputs per event: ``t`` int64 µs, ``x``, ``y`` uint16 (top-left origin), ``p`` int8 ±1 and
``off`` int64, the byte offset in the file of the record behind the event. A coordinate past the
chip's size becomes 65535, so the reader's sensor check reports it with its byte offset.

Time (both formats): the raw counter is unwrapped (AEDAT 2.0: the 32-bit timestamp read unsigned,
a step back by more than 2**31 is a wrap-around; AEDAT 3.1: the packet's ``eventTSOverflow``).
A step back of at least ``reset_backstep_us`` is a timestamp reset of the camera (jAER's "reset
timestamps", cAER's TIMESTAMP_RESET): time is continued from the last timestamp and the reset is
counted (``CNT_RESETS``). Smaller steps back are passed on as decreasing time, which the reader
rejects (``--sort`` repairs them).
"""

from __future__ import annotations

import numpy as np

from pcaflow._jit import njit

# -- decoder state --------------------------------------------------------------------------
ST_HAVE = 0          # 1 once a timestamp has been seen
ST_LAST_RAW = 1      # AEDAT 2.0: last raw 32-bit timestamp (unsigned)
ST_WRAPS = 2         # AEDAT 2.0: 32-bit wrap-arounds so far
ST_OFFSET = 3        # µs added by reset repairs so far
ST_LAST_T = 4        # last output time (µs), after repairs
ST_IMU_NEXT = 5      # AEDAT 2.0: next IMU word code expected (-1: no sample open)
ST_IMU_T = 6         # AEDAT 2.0: time of the open IMU sample
ST_IMU_BYTE = 7      # AEDAT 2.0: byte offset of the open sample's first word
ST_IMU_VALUES = 8    # 7 slots: raw values of the open IMU sample
STATE_SIZE = 15

# -- counts ---------------------------------------------------------------------------------
CNT_APS = 0            # APS (frame) ADC samples skipped
CNT_SPECIAL = 1        # special / external-input events skipped
CNT_IMU_BROKEN = 2     # IMU samples dropped because their 7 words were not complete and in order
CNT_WRAPS = 3          # timestamp wrap-arounds unwrapped
CNT_RESETS = 4         # timestamp resets repaired
CNT_INVALID = 5        # AEDAT 3.1: events whose valid bit is 0
N_COUNTS = 6

# -- layouts and error codes ----------------------------------------------------------------
LAYOUT_DVS128 = 0
LAYOUT_DAVIS = 1
ERR_NONE = 0
ERR_UNKNOWN_ADDRESS = 1

#: Words of one jAER IMU sample: ax, ay, az, temperature, gx, gy, gz (type codes 0-6).
IMU_WORDS = 7
#: Default smallest step back (µs) taken as a timestamp reset rather than disorder.
RESET_BACKSTEP_US = 100_000

_OFF = 65535


def new_state() -> np.ndarray:
    """A fresh decoder state (no time yet, no IMU sample open)."""
    state = np.zeros(STATE_SIZE, np.int64)
    state[ST_IMU_NEXT] = -1
    return state


@njit
def _repaired_time(t, state, counts, reset_backstep_us):
    """``t`` (µs, unwrapped) with the reset repairs applied; updates the state."""
    if state[ST_HAVE] != 0:
        out = t + state[ST_OFFSET]
        if state[ST_LAST_T] - out >= reset_backstep_us:
            state[ST_OFFSET] += state[ST_LAST_T] - out
            counts[CNT_RESETS] += 1
            out = state[ST_LAST_T]
    else:
        out = t
        state[ST_HAVE] = 1
    state[ST_LAST_T] = out
    return out


@njit
def _aedat2_kernel(buf, nrec, base_byte, layout, width, height, reset_backstep_us, state, counts,
                   t_out, x_out, y_out, p_out, off_out, n0, imu_t, imu_raw, imu_off, m0):
    """Decode ``nrec`` 8-byte big-endian records (int32 address, int32 timestamp) of ``buf``.

    DVS128 addresses: bit 0 polarity (0 = ON), bits 7-1 x, bits 14-8 y, bit 15 special (sync);
    anything in bits 31-16 is an unknown type. DAVIS: bit 31 set and bits 11-10 both set: IMU word
    (type code bits 30-28, value bits 27-12, int16); bit 31 set otherwise: APS sample (skipped);
    bit 31 clear: bits 11-10 = 01 external-input event (skipped), 00 / 10 DVS event OFF / ON with
    x in bits 21-12 and y in bits 30-22; 11 is an unknown type. jAER flips the raw x (x = W-1-raw)
    and puts y = 0 at the bottom; we return the top-left origin: x = W-1-raw_x, y = H-1-raw_y
    (DVS128 and DAVIS alike).

    Stops early when the event or IMU output is full. Returns ``(n, m, used, err)``.
    """
    cap = t_out.shape[0]
    imu_cap = imu_t.shape[0]
    n = n0
    m = m0
    err = ERR_NONE
    i = 0
    half = np.int64(1) << 31
    while i < nrec:
        if n + 1 > cap or m + 1 > imu_cap:
            break
        b = 8 * i
        addr = (np.int64(buf[b]) << 24) | (np.int64(buf[b + 1]) << 16) | \
            (np.int64(buf[b + 2]) << 8) | np.int64(buf[b + 3])
        raw = (np.int64(buf[b + 4]) << 24) | (np.int64(buf[b + 5]) << 16) | \
            (np.int64(buf[b + 6]) << 8) | np.int64(buf[b + 7])
        # classify before touching the time state, so a bad record leaves it unchanged
        is_imu = False
        if layout == LAYOUT_DAVIS:
            if addr >> 31:
                is_imu = (addr & 0xC00) == 0xC00
                if is_imu and ((addr >> 28) & 7) == 7:
                    err = ERR_UNKNOWN_ADDRESS
                    break
            elif ((addr >> 10) & 3) == 3:
                err = ERR_UNKNOWN_ADDRESS
                break
        elif addr >> 16:
            err = ERR_UNKNOWN_ADDRESS
            break
        if state[ST_HAVE] != 0 and raw < state[ST_LAST_RAW] and state[ST_LAST_RAW] - raw > half:
            state[ST_WRAPS] += 1
            counts[CNT_WRAPS] += 1
        state[ST_LAST_RAW] = raw
        t = _repaired_time((state[ST_WRAPS] << 32) + raw, state, counts, reset_backstep_us)
        if is_imu:
            code = (addr >> 28) & 7
            value = (addr >> 12) & 0xFFFF
            if value >= 32768:
                value -= 65536
            if code == 0:
                if state[ST_IMU_NEXT] >= 0:
                    counts[CNT_IMU_BROKEN] += 1
                state[ST_IMU_NEXT] = 1
                state[ST_IMU_T] = t
                state[ST_IMU_BYTE] = base_byte + b
                state[ST_IMU_VALUES] = value
            elif code == state[ST_IMU_NEXT]:
                state[ST_IMU_VALUES + code] = value
                state[ST_IMU_NEXT] = code + 1
                if code == IMU_WORDS - 1:
                    imu_t[m] = state[ST_IMU_T]
                    imu_off[m] = state[ST_IMU_BYTE]
                    for k in range(IMU_WORDS):
                        imu_raw[m, k] = state[ST_IMU_VALUES + k]
                    m += 1
                    state[ST_IMU_NEXT] = -1
            else:
                if state[ST_IMU_NEXT] >= 0:
                    counts[CNT_IMU_BROKEN] += 1
                    state[ST_IMU_NEXT] = -1
        else:
            if state[ST_IMU_NEXT] >= 0:          # an IMU sample cut by another record
                counts[CNT_IMU_BROKEN] += 1
                state[ST_IMU_NEXT] = -1
            if layout == LAYOUT_DAVIS:
                if addr >> 31:
                    counts[CNT_APS] += 1
                elif ((addr >> 10) & 3) == 1:
                    counts[CNT_SPECIAL] += 1
                else:
                    rx = (addr >> 12) & 0x3FF
                    ry = (addr >> 22) & 0x1FF
                    t_out[n] = t
                    x_out[n] = width - 1 - rx if rx < width else _OFF
                    y_out[n] = height - 1 - ry if ry < height else _OFF
                    p_out[n] = 1 if (addr >> 11) & 1 else -1
                    off_out[n] = base_byte + b
                    n += 1
            else:
                if (addr >> 15) & 1:
                    counts[CNT_SPECIAL] += 1
                else:
                    rx = (addr >> 1) & 0x7F
                    ry = (addr >> 8) & 0x7F
                    t_out[n] = t
                    x_out[n] = width - 1 - rx if rx < width else _OFF
                    y_out[n] = height - 1 - ry if ry < height else _OFF
                    p_out[n] = -1 if addr & 1 else 1
                    off_out[n] = base_byte + b
                    n += 1
        i += 1
    return n, m, i, err


@njit
def _aedat3_polarity_kernel(buf, nevents, event_size, ts_offset, overflow, base_byte,
                            reset_backstep_us, state, counts, t_out, x_out, y_out, p_out,
                            off_out, n0):
    """Decode the ``nevents`` polarity events (little-endian) of one AEDAT 3.1 packet body.

    Event: uint32 data (bit 0 valid, bit 1 polarity 1 = ON, bits 16-2 y, bits 31-17 x) and int32
    timestamp at ``ts_offset``; t = overflow * 2**31 + timestamp (µs). Invalid events are counted
    and skipped. cAER's origin is top-left already. Returns the new fill level.
    """
    n = n0
    base = np.int64(overflow) << 31
    for i in range(nevents):
        b = i * event_size
        data = np.int64(buf[b]) | (np.int64(buf[b + 1]) << 8) | (np.int64(buf[b + 2]) << 16) | \
            (np.int64(buf[b + 3]) << 24)
        tb = b + ts_offset
        ts = np.int64(buf[tb]) | (np.int64(buf[tb + 1]) << 8) | (np.int64(buf[tb + 2]) << 16) | \
            (np.int64(buf[tb + 3]) << 24)
        if ts >= 2147483648:
            ts -= 4294967296
        if (data & 1) == 0:
            counts[CNT_INVALID] += 1
            continue
        t_out[n] = _repaired_time(base + ts, state, counts, reset_backstep_us)
        x_out[n] = min((data >> 17) & 0x7FFF, _OFF)
        y_out[n] = (data >> 2) & 0x7FFF
        p_out[n] = 1 if (data >> 1) & 1 else -1
        off_out[n] = base_byte + b
        n += 1
    return n


@njit
def _aedat3_times_kernel(buf, nevents, event_size, ts_offset, overflow, reset_backstep_us, state,
                         counts, t_out, valid_out):
    """Main timestamps (µs, reset repairs applied) and valid bits of any AEDAT 3.1 packet's
    events, so non-polarity packets share the polarity events' time state."""
    base = np.int64(overflow) << 31
    for i in range(nevents):
        b = i * event_size
        tb = b + ts_offset
        ts = np.int64(buf[tb]) | (np.int64(buf[tb + 1]) << 8) | (np.int64(buf[tb + 2]) << 16) | \
            (np.int64(buf[tb + 3]) << 24)
        if ts >= 2147483648:
            ts -= 4294967296
        valid = (buf[b] & 1) != 0
        valid_out[i] = valid
        if valid:
            t_out[i] = _repaired_time(base + ts, state, counts, reset_backstep_us)
        else:
            t_out[i] = 0
