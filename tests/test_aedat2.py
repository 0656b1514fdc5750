"""jAER AEDAT 2.0: the real DAVIS240C recording, the kernel against the naive decoder, IMU
scaling and axes, repairs and errors, flow and VO through the CLI."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

import naive_aedat as N
from pcaflow.datasets import registry
from pcaflow.datasets.formats import aedat2
from pcaflow.datasets.formats import aedat_kernels as K
from pcaflow.errors import ConfigError, EventFileError

REAL = ("aedat2", "IMU_translBoxes.aedat")


def pcaflow(*args, check=True):
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", *map(str, args)],
                         capture_output=True, text=True)
    if check and res.returncode != 0:
        raise AssertionError(f"pcaflow {args} failed:\n{res.stderr}")
    return res


@pytest.fixture(scope="module")
def real(shared_data):
    return shared_data.joinpath(*REAL)


def write(tmp_path, name, data: bytes):
    p = tmp_path / name
    p.write_bytes(data)
    return p


def random_davis_stream(rng, n=3000, width=240, height=180):
    """DVS events, APS samples, external-input events and whole IMU samples, time-ordered."""
    addrs, ts = [], []
    t = 1_000
    while len(addrs) < n:
        t += int(rng.integers(0, 5))
        kind = rng.random()
        if kind < 0.8:
            addrs.append(N.davis_dvs(int(rng.integers(width)), int(rng.integers(height)),
                                     int(rng.choice([-1, 1])), width, height))
            ts.append(t)
        elif kind < 0.88:
            addrs.append(0x80000000 | int(rng.integers(0, 1 << 22)) & ~0xC00)
            ts.append(t)
        elif kind < 0.9:
            addrs.append(1 << 10)
            ts.append(t)
        else:
            words = N.davis_imu_words(rng.integers(-30000, 30000, 7))
            if rng.random() < 0.1:
                words = words[:int(rng.integers(1, 7))]        # a broken sample
            addrs += words
            ts += [t] * len(words)
    return addrs, ts


def test_real_file_info_targets(real):
    info = json.loads(pcaflow("info", real, "--json").stdout)
    assert info["meta_chip"] == "DAVIS240C" and info["sensor"] == "240x180"
    assert "AEChip" in info["sensor_source"]
    assert info["events"] == 162_771 and info["imu_samples"] == 4_833
    assert abs(info["duration_s"] - 2.07) < 0.005 and info["t_first_us"] == 294_976_755
    assert info["max_x"] == 239 and info["max_y"] == 179 and info["calibration"]
    assert info["skipped"]["imu_incomplete_samples"] == 1      # the file ends inside a sample
    assert info["repairs"] == {"timestamp_resets": 0}
    assert "imu3_GYRO_CONFIG" in info["meta_imu_gyro_full_scale"]


def test_kernel_agrees_with_naive_on_real_file_for_any_block(real):
    data = real.read_bytes()
    header = aedat2.read_header(real)
    (t, x, y, p), imu, counts = N.decode_aedat2(data[header.data_offset:], "davis", 240, 180)
    for block in (8, 1000, 1 << 16, 1 << 30):
        src = aedat2.Aedat2Source(real, block_bytes=block, chunk_events=5000)
        ev = src.read()
        assert ev.t.tolist() == t and ev.x.tolist() == x and ev.y.tolist() == y
        assert ev.p.tolist() == p
    assert src.skipped == {"aps_samples": counts["aps"], "special_events": counts["special"],
                           "imu_incomplete_samples": counts["imu_broken"]}
    seq = registry.open_sequence(real)
    assert seq.imu.t_us.tolist() == [s[0] for s in imu]
    raw = np.array([s[1] for s in imu], float)
    scale = aedat2.imu_scale(header.prefs)
    assert np.allclose(seq.imu.gyro_rad_s, raw[:, 4:] * [-1, 1, -1] * np.pi / 180 / 32.8)
    assert np.allclose(seq.imu.accel_m_s2, raw[:, :3] * [-1, 1, -1] * 9.80665 / 4096)
    assert scale.gyro_full_scale_deg_s == 1000 and scale.accel_full_scale_g == 8


@pytest.mark.parametrize("layout", ["davis", "dvs128"])
def test_kernel_agrees_with_naive_on_random_streams(tmp_path, layout):
    rng = np.random.default_rng(3)
    if layout == "davis":
        addrs, ts = random_davis_stream(rng)
        chip, size = "eu.seebetter.ini.chips.davis.DAVIS240C", (240, 180)
    else:
        n = 2000
        addrs = [N.dvs128_dvs(int(a), int(b), int(c)) for a, b, c in
                 zip(rng.integers(0, 128, n), rng.integers(0, 128, n), rng.choice([-1, 1], n))]
        addrs[::50] = [0x8000] * len(addrs[::50])               # sync events
        ts = np.cumsum(rng.integers(0, 4, n)).tolist()
        chip, size = "ch.unizh.ini.jaer.chip.retina.DVS128", (128, 128)
    body = N.aedat2_records(addrs, ts)
    path = write(tmp_path, "r.aedat", N.aedat2_header(chip) + body)
    (t, x, y, p), imu, counts = N.decode_aedat2(body, layout, *size)
    for block, chunk in ((8, 7), (4096, 100), (1 << 20, 1 << 20)):
        src = aedat2.Aedat2Source(path, block_bytes=block, chunk_events=chunk)
        ev = src.read()
        assert (ev.width, ev.height) == size
        assert ev.t.tolist() == t and ev.x.tolist() == x and ev.y.tolist() == y and ev.p.tolist() == p
        assert src.skipped["special_events"] == counts["special"] > 0
        assert src.skipped["imu_incomplete_samples"] == counts["imu_broken"]
    if layout == "davis":
        got, _ = aedat2.read_imu(aedat2.Aedat2Source(path, block_bytes=24, chunk_events=3))
        assert got.t_us.tolist() == [s[0] for s in imu] and counts["imu_broken"] > 0


def test_top_left_origin_and_polarity(tmp_path):
    addrs = [N.davis_dvs(0, 0, 1), N.davis_dvs(239, 179, -1)]
    path = write(tmp_path, "o.aedat", N.aedat2_header() + N.aedat2_records(addrs, [5, 6]))
    ev = registry.read_events(path)
    # raw address of the top-left ON pixel: x field 239, y field 179 (jAER: bottom-left origin)
    assert (addrs[0] >> 12) & 0x3FF == 239 and (addrs[0] >> 22) & 0x1FF == 179
    assert ev.x.tolist() == [0, 239] and ev.y.tolist() == [0, 179] and ev.p.tolist() == [1, -1]


def test_wrap_around_and_reset_are_repaired(tmp_path):
    ts = [2**32 - 20, 2**32 - 10, 5, 15, 3_000_000, 3_000_010, 100, 110]
    addrs = [N.davis_dvs(i, i, 1) for i in range(len(ts))]
    path = write(tmp_path, "w.aedat", N.aedat2_header() + N.aedat2_records(addrs, ts))
    src = registry.open_events(path)
    ev = src.read()
    assert ev.t.tolist() == [2**32 - 20, 2**32 - 10, 2**32 + 5, 2**32 + 15, 2**32 + 3_000_000,
                             2**32 + 3_000_010, 2**32 + 3_000_010, 2**32 + 3_000_020]
    assert src.repairs["timestamp_resets"] == 1 and src.metadata()["timestamp_wraps"] == 1
    small = write(tmp_path, "s.aedat", N.aedat2_header() + N.aedat2_records(addrs[:3], [50, 40, 60]))
    with pytest.raises(EventFileError, match=r"byte \d+.*earlier than"):
        registry.read_events(small)
    assert registry.open_events(small, sort=True).read().t.tolist() == [40, 50, 60]


def test_errors_name_file_and_byte(tmp_path):
    good = N.aedat2_header() + N.aedat2_records([N.davis_dvs(1, 2, 1)] * 3, [1, 2, 3])
    cut = write(tmp_path, "cut.aedat", good[:-3])
    with pytest.raises(EventFileError, match=r"cut.aedat, byte \d+: file ends inside an 8-byte"):
        registry.read_events(cut)
    off = len(N.aedat2_header()) + 8
    bad = write(tmp_path, "bad.aedat", N.aedat2_header() + N.aedat2_records(
        [N.davis_dvs(1, 2, 1), 0xC00, N.davis_dvs(1, 2, 1)], [1, 2, 3]))
    with pytest.raises(EventFileError, match=rf"bad.aedat, byte {off}: address 0x00000c00 is of no known"):
        registry.read_events(bad)
    dvs = write(tmp_path, "d.aedat", N.aedat2_header("ch.unizh.ini.jaer.chip.retina.DVS128") +
                N.aedat2_records([N.dvs128_dvs(1, 1, 1), 0x10000], [1, 2]))
    with pytest.raises(EventFileError, match="no known DVS128 type"):
        registry.read_events(dvs)
    wide = write(tmp_path, "x.aedat", N.aedat2_header() + N.aedat2_records([250 << 12], [1]))
    with pytest.raises(EventFileError, match=rf"byte {off - 8}.*outside the 240x180"):
        registry.read_events(wide)
    unknown = write(tmp_path, "u.aedat", N.aedat2_header("org.example.MyChip") + good[-24:])
    with pytest.raises(EventFileError, match=r"unknown jAER chip org.example.MyChip: pass the "
                       r"sensor size with --sensor WxH"):
        registry.open_events(unknown)
    assert len(registry.read_events(unknown, width=240, height=180)) == 3
    with pytest.raises(ConfigError):
        registry.open_events(unknown, width=240)
    res = pcaflow("info", unknown, check=False)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.count("\n") == 1 and "--sensor WxH" in res.stderr


def test_registry_sniffs_the_aedat_version(tmp_path):
    v4 = write(tmp_path, "a.aedat", b"#!AER-DAT4.0\r\n\x00\x00")
    assert registry.format_module(v4).__name__.endswith("aedat4")
    v1 = write(tmp_path, "b.aedat", b"#!AER-DAT1.0\r\n")
    with pytest.raises(EventFileError, match=r"b.aedat, byte 0: AEDAT version '1.0'"):
        registry.open_events(v1)


def test_imu_scale_from_header_and_defaults():
    prefs = {"ImuGyroScale": "GyroFullScaleDegPerSec250", "ImuAccelScale": "ImuAccelScaleG2"}
    s = aedat2.imu_scale(prefs)
    assert (s.gyro_full_scale_deg_s, s.accel_full_scale_g) == (250, 2)
    assert s.gyro_source == "ImuGyroScale" and np.isclose(s.gyro_rad_s_per_lsb, np.pi / 180 / 131)
    reg = aedat2.imu_scale({**prefs, "CPLDByte.imu3_GYRO_CONFIG": "24", "CPLDByte.imu4_ACCEL_CONFIG": "8"})
    assert (reg.gyro_full_scale_deg_s, reg.accel_full_scale_g) == (2000, 4)   # register wins
    none = aedat2.imu_scale({})
    assert (none.gyro_full_scale_deg_s, none.accel_full_scale_g) == (1000, 8)
    assert none.gyro_source.startswith("default") and none.accel_source.startswith("default")


def test_header_without_imu_settings_uses_documented_defaults(tmp_path):
    values = [0, -4096, 0, 0, 328, 0, 0]        # -1 g on raw y, +10 deg/s on raw x at 1000 deg/s / 8 g
    path = write(tmp_path, "i.aedat", N.aedat2_header() + N.aedat2_records(
        N.davis_imu_words(values) + [N.davis_dvs(3, 3, 1)], [10] * 7 + [11]))
    seq = registry.open_sequence(path)
    assert len(seq.imu) == 1 and seq.imu.t_us.tolist() == [10]
    assert np.allclose(seq.imu.accel_m_s2[0], [0, -9.80665, 0])
    assert np.allclose(seq.imu.gyro_rad_s[0], [-np.radians(10), 0, 0])
    assert "default" in seq.events.metadata()["imu_gyro_full_scale"]
    # no lens focal length in the header: the nominal camera with the documented 4.5 mm lens
    assert np.isclose(seq.camera.fx, 4.5 / 18.5e-3) and seq.camera.cx == 119.5
    assert "default 4.5 mm" in seq.extra["camera_source"]


@pytest.mark.slow
def test_imu_axes_agree_with_gravity_and_the_visual_rotation(real, tmp_path):
    """The camera frame of the IMU, checked on the real recording.

    Gravity: at rest-like motion the specific force points up, i.e. along camera -y. Rotation:
    the recording pans (the only gyro axis whose rate changes beyond noise is y; the others are
    constant biases), and the rotation pcaflow's VO estimates is dominated by the same axis with
    the same sign.
    """
    seq = registry.open_sequence(real)
    a = seq.imu.accel_m_s2.mean(axis=0)
    assert a[1] < -9.5 and abs(a[0]) < 0.5 and abs(a[2]) < 0.5
    out = tmp_path / "traj.txt"
    # 20 ms windows without the planarity gate: 93 of 100 windows measure a rotation (the
    # default 60 ms windows of this sparse recording are mostly rotation or bridged ones)
    pcaflow("vo", real, "--vo-solver", "rotation", "--vo-max-eigen-ratio", "1",
            "--vo-min-window-flow-events", "0", "--no-vo-use-imu",
            "--out", out)
    rows = [r for r in csv.DictReader(open(str(out) + ".windows.csv")) if r["valid"] == "1"]
    assert len(rows) >= 15
    w_vis = np.array([[float(r[f"w{c}_rad_s"]) for c in "xyz"] for r in rows])
    w_gyro = np.array([seq.imu.slice_time(int(r["t_start_us"]), int(r["t_end_us"])).gyro_rad_s.mean(0)
                       for r in rows])
    mean_vis = w_vis.mean(axis=0)
    assert np.argmax(np.abs(mean_vis)) == 1 and np.argmax(w_gyro.std(axis=0)) == 1
    assert np.sign(mean_vis[1]) == np.sign(w_gyro[:, 1].mean()) == -1


@pytest.mark.slow
def test_vo_runs_visual_and_visual_inertial(real, tmp_path):
    """Visual VO with the nominal DAVIS240C camera, and VO with the file's IMU. The camera
    hardly accelerates (the accelerometer stays at gravity within 0.02 m/s^2), so the metric
    scale is not observable: the fusion must say so in one line and keep the visual result."""
    vis = tmp_path / "v.txt"
    res = pcaflow("vo", real, "--vo-solver", "rotation", "--vo-max-eigen-ratio", "1",
                  "--vo-min-window-flow-events", "0",
                  "--no-vo-use-imu", "--out", vis)
    assert "IMU not fused: disabled" in res.stderr and len(vis.read_text().splitlines()) > 10
    rows = list(csv.DictReader(open(str(vis) + ".windows.csv")))
    assert sum(r["valid"] == "1" for r in rows) >= 15
    vi = tmp_path / "vi.txt"
    res = pcaflow("vo", real, "--vo-solver", "general", "--vo-max-eigen-ratio", "1",
                  "--vo-min-window-flow-events", "0", "--out", vi)
    assert "Traceback" not in res.stderr and vi.exists()
    status = [line for line in res.stderr.splitlines() if line.startswith("IMU ")]
    assert len(status) == 1
    # fused, or one line saying why not: the scale not observable, or the general solver's
    # windows disagreeing beyond their covariances (vo.max_chi2_ratio; 100x measured here)
    assert (status[0].startswith("IMU fused") or "scale is not observable" in status[0]
            or "relative poses disagree with each other" in status[0])
    # default options: the IMU fusion reports the unobservable scale and keeps the visual result
    res = pcaflow("vo", real, "--out", tmp_path / "d.txt")
    assert "Traceback" not in res.stderr and "scale is not observable" in res.stderr


@pytest.mark.slow
def test_convert_to_text_and_h5_and_back_is_lossless(real, tmp_path):
    ev = registry.read_events(real)
    pcaflow("convert", real, tmp_path / "e.txt")
    pcaflow("convert", real, tmp_path / "e.h5")
    pcaflow("convert", tmp_path / "e.h5", tmp_path / "back.txt")
    assert registry.read_events(tmp_path / "e.txt").equals(ev)
    assert registry.read_events(tmp_path / "e.h5").equals(ev)
    assert registry.read_events(tmp_path / "back.txt").equals(ev)


def test_synthetic_flow_benchmark_file_with_shared_timestamps_gives_flow(tmp_path):
    """jAER's synthetic optical-flow benchmark style: 240x180, every event of one bar edge at
    one timestamp; a bar moving right at 1 px per ms gives flow of about +1000 px/s."""
    addrs, ts = [], []
    for k in range(150):
        x = 40 + k
        for y in range(40, 140):
            addrs.append(N.davis_dvs(x, y, 1))
            ts.append(1000 * k)
    path = write(tmp_path, "TranslatingBarX.aedat", N.aedat2_header() + N.aedat2_records(addrs, ts))
    ev = registry.read_events(path)
    assert len(ev) == 15_000 and len(np.unique(ev.t)) == 150
    out = tmp_path / "flow.npz"
    pcaflow("flow", path, "--method", "pca", "--out", out)
    flow = np.load(out)
    ok = flow["valid"]
    assert ok.mean() > 0.3
    assert abs(np.median(flow["vx"][ok]) - 1000) < 100 and abs(np.median(flow["vy"][ok])) < 100


def test_default_camera_mechanism():
    from pcaflow.calib.davis import default_davis_camera, pixel_pitch_um
    cam = default_davis_camera("DAVIS346B", 346, 260, 6.0)
    assert np.isclose(cam.fx, 6000 / 18.5) and (cam.cx, cam.cy) == (172.5, 129.5)
    assert pixel_pitch_um("DAVIS640") is None
    with pytest.raises(ConfigError, match="no pixel pitch"):
        default_davis_camera("Davis640", 640, 480)


def test_kernel_state_is_block_independent_for_an_imu_sample_split_across_blocks():
    words = N.davis_imu_words([1, 2, 3, 4, 5, 6, 7])
    body = np.frombuffer(N.aedat2_records(words, [9] * 7), np.uint8)
    state, counts = K.new_state(), np.zeros(K.N_COUNTS, np.int64)
    out = [np.empty(4, d) for d in (np.int64, np.uint16, np.uint16, np.int8, np.int64)]
    imu = (np.empty(4, np.int64), np.empty((4, 7), np.int16), np.empty(4, np.int64))
    m = 0
    for a, b in ((0, 3), (3, 7)):
        _, m, used, err = K._aedat2_kernel(body[8 * a:], b - a, 8 * a, K.LAYOUT_DAVIS, 240, 180,
                                           K.RESET_BACKSTEP_US, state, counts, *out, 0, *imu, m)
        assert err == K.ERR_NONE and used == b - a
    assert m == 1 and imu[1][0].tolist() == [1, 2, 3, 4, 5, 6, 7] and imu[0][0] == 9
