"""Mutation fuzzing of every reader and side-file parser, seeded from the real recordings.

Each seed is a real sample of ``../shared/data`` (or a file pcaflow writes from one: HDF5,
ROS bags, ``.zip``, IMU and ground-truth tables, calibration YAML, a TOML configuration). A
seeded numpy mutator makes mutants of it (bit flips, byte overwrites with random or boundary
values, truncations, insertions, deletions, duplicated spans, and for text number tokens
replaced by extreme ones). Every mutant must end in one of:

* a clean error: a :class:`~pcaflow.errors.PcaflowError` whose message is one line (and no
  Python warning on the way, which would be a second line on stderr);
* accepted, with every invariant true: event ``t`` int64 non-decreasing, ``x < width``,
  ``y < height``, ``p`` +1/-1; IMU samples and poses finite and in time order; camera values
  finite.

Anything else (another exception, a broken invariant, a mutant taking longer than
:data:`HANG_S`) fails. ``make test`` runs :data:`SMALL_BUDGET` mutants per input kind with fixed
seeds (a few seconds per reader); ``make fuzz`` runs this file as a script with a large budget
and prints a table (mutants, outcomes, errors that name a position)::

    .venv/bin/python tests/test_fuzz.py --mutants 1000 [--kinds ecd_txt,hdf5] [--seed 1]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import re
import signal
import sys
import tempfile
import time
import warnings
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:  # run as a script: the helpers beside this file
    sys.path.insert(0, str(HERE))

from pcaflow.errors import ConfigError, FileFormatError, PcaflowError  # noqa: E402

SHARED = Path(os.environ.get("PCAFLOW_SHARED_DATA", HERE.parents[0].parent / "shared" / "data"))

#: Mutants per input kind in the normal test suite (deterministic seeds).
SMALL_BUDGET = 40
#: A mutant that takes longer than this (seconds) is a hang.
HANG_S = 15
#: Events kept from the real ECD windows for the text-based seeds (smaller files, faster mutants).
SEED_EVENTS = 1500

_POSITION = re.compile(r"(line \d|byte \d|events\[\d|packet #\d|message #\d|HDF5 object /|"
                       r"HDF5 attribute|events\(\d|variable '|\[\w[\w-]*\]|key '|sample \d|"
                       r"zip (member|central)|IOHeader|metadata\.yaml|storage header|event #\d|end of document)")


# -- seeds ------------------------------------------------------------------------------------

def _ecd_lines(n=SEED_EVENTS) -> bytes:
    src = SHARED / "ecd_windows" / "shapes_translation" / "events.txt"
    with open(src, "rb") as f:
        return b"".join(f.readline() for _ in range(n))


def build_seeds(folder: Path) -> dict[str, Path]:
    """Seed files of every input kind, written into ``folder`` from the real recordings."""
    from pcaflow.config import to_toml
    from pcaflow.datasets.formats import aedat4, ecd, hdf5
    from pcaflow.datasets.formats.imu_io import write_ecd_imu
    from pcaflow.datasets.formats.trajectory_io import read_ecd_groundtruth, write_tum
    from pcaflow.flow.run import default_options

    folder.mkdir(parents=True, exist_ok=True)
    seeds: dict[str, Path] = {}
    text = _ecd_lines()
    (folder / "ecd_txt").mkdir(exist_ok=True)
    (folder / "ecd_txt" / "events.txt").write_bytes(text)
    seeds["ecd_txt"] = folder / "ecd_txt" / "events.txt"
    with zipfile.ZipFile(folder / "events.zip", "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("events.txt", text)
    seeds["ecd_zip"] = folder / "events.zip"
    events = ecd.open_events(seeds["ecd_txt"]).read()
    hdf5.write_h5(folder / "events.h5", events, compression="gzip")
    seeds["hdf5"] = folder / "events.h5"
    seeds["aedat4"] = SHARED / "aedat4" / "davis346.aedat4"
    seeds["aedat4_dvx"] = SHARED / "aedat4" / "dvxplorer.aedat4"
    # MATLAB: the first rows of stripes.mat as v5 (compressed) and as v7.3 (HDF5)
    import h5py
    import scipy.io
    rows = scipy.io.loadmat(SHARED / "lifetime" / "stripes.mat")["events"][:SEED_EVENTS]
    scipy.io.savemat(folder / "stripes_v5.mat", {"events": rows}, do_compression=True)
    seeds["mat_v5"] = folder / "stripes_v5.mat"
    with h5py.File(folder / "stripes_v73.mat", "w", userblock_size=512) as f:
        f.create_dataset("events", data=np.ascontiguousarray(rows.T.astype(np.float64)))
    with open(folder / "stripes_v73.mat", "r+b") as f:  # MATLAB's 128-byte v7.3 header
        f.write(b"MATLAB 7.3 MAT-file".ljust(116, b" ") + bytes(8) + b"\x00\x02IM")
    seeds["mat_v73"] = folder / "stripes_v73.mat"
    # Prophesee, AEDAT 2: the header and about 64 kB of whole 8-byte records of the real files
    from pcaflow.datasets.formats import aedat2, prophesee
    for kind, src, header in (("evt2", SHARED / "prophesee" / "evt2_sample.raw", prophesee),
                              ("evt3", SHARED / "prophesee" / "evt3_sample.raw", prophesee),
                              ("dat", SHARED / "prophesee" / "ncars_sample.dat", prophesee),
                              ("aedat2", SHARED / "aedat2" / "IMU_translBoxes.aedat", aedat2)):
        if not src.exists():
            continue
        start = header.read_header(src).data_offset
        data = src.read_bytes()
        cut = min(len(data), start + ((1 << 16) // 8) * 8)
        ext = ".aedat" if kind == "aedat2" else src.suffix
        (folder / f"{kind}{ext}").write_bytes(data[:cut])
        seeds[kind] = folder / f"{kind}{ext}"
    # AEDAT 3.1: no real file exists; polarity, IMU6 and special packets written from the
    # format's specification (tests/naive_aedat.py)
    import naive_aedat as NA
    rng = np.random.default_rng(5)
    n = 600
    ts = 1_000_000 + np.cumsum(rng.integers(0, 300, n))
    body = NA.polarity_events(rng.integers(0, 240, n), rng.integers(0, 180, n),
                              rng.choice([-1, 1], n), ts)
    imu = NA.imu6_events(ts[::100], [(0.0, -1.0, 0.0)] * 6, [(1.0, 2.0, 3.0)] * 6, [30.0] * 6)
    (folder / "aedat3.aedat").write_bytes(
        NA.aedat3_header() + NA.aedat3_packet(1, body, 8) + NA.aedat3_packet(3, imu, 36)
        + NA.aedat3_packet(0, NA.special_events(ts[:3], [1, 2, 3]), 8))
    seeds["aedat3"] = folder / "aedat3.aedat"
    # side files
    seeds["calib_ecd"] = SHARED / "ecd_windows" / "shapes_translation" / "calib.txt"
    cam = (SHARED / "ecd_windows" / "shapes_translation" / "calib.txt").read_text().split()
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = cam
    (folder / "kalibr.yaml").write_text(
        f"cam0:\n  camera_model: pinhole\n  intrinsics: [{fx}, {fy}, {cx}, {cy}]\n"
        f"  distortion_model: radtan\n  distortion_coeffs: [{k1}, {k2}, {p1}, {p2}]\n"
        f"  resolution: [240, 180]\n  rostopic: /dvs/image_raw\n")
    seeds["calib_kalibr"] = folder / "kalibr.yaml"
    (folder / "camera_info.yaml").write_text(
        f"image_width: 240\nimage_height: 180\ncamera_name: davis\ncamera_matrix:\n  rows: 3\n"
        f"  cols: 3\n  data: [{fx}, 0, {cx}, 0, {fy}, {cy}, 0, 0, 1]\n"
        f"distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n"
        f"  data: [{k1}, {k2}, {p1}, {p2}, {k3}]\n")
    seeds["calib_ros"] = folder / "camera_info.yaml"
    (folder / "opencv.yaml").write_text(
        f"%YAML:1.0\n---\nimage_width: 240\nimage_height: 180\ncamera_matrix: !!opencv-matrix\n"
        f"   rows: 3\n   cols: 3\n   dt: d\n   data: [ {fx}, 0., {cx}, 0., {fy}, {cy}, 0., 0., 1. ]\n"
        f"distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n"
        f"   data: [ {k1}, {k2}, {p1}, {p2}, {k3} ]\n")
    seeds["calib_opencv"] = folder / "opencv.yaml"
    gt_src = SHARED / "ecd_mocap" / "shapes_rotation_2s" / "groundtruth.txt"
    seeds["gt_ecd"] = gt_src
    gt = read_ecd_groundtruth(gt_src)
    write_tum(folder / "traj.tum", gt)
    seeds["gt_tum"] = folder / "traj.tum"
    lines = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],"
             "q_RS_y [],q_RS_z []"]
    for t, p, q in zip(gt.t_us.tolist(), gt.p_w_b.tolist(), gt.quat_xyzw.tolist()):
        lines.append(f"{t * 1000},{p[0]!r},{p[1]!r},{p[2]!r},{q[3]!r},{q[0]!r},{q[1]!r},{q[2]!r}")
    (folder / "gt_euroc.csv").write_text("\n".join(lines) + "\n")
    seeds["gt_euroc"] = folder / "gt_euroc.csv"
    lines = ["Format Version,1.23,Take Name,take,Rotation Type,Quaternion,Length Units,Meters", "",
             ",Type,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body",
             ",Name,cam,cam,cam,cam,cam,cam,cam", ",ID,1,1,1,1,1,1,1",
             ",,Rotation,Rotation,Rotation,Rotation,Position,Position,Position",
             "Frame,Time (Seconds),X,Y,Z,W,X,Y,Z"]
    for k, (t, p, q) in enumerate(zip(gt.t_us[:80].tolist(), gt.p_w_b.tolist(),
                                      gt.quat_xyzw.tolist())):
        lines.append(f"{k},{(t - int(gt.t_us[0])) / 1e6:.6f},{q[0]!r},{q[1]!r},{q[2]!r},{q[3]!r},"
                     f"{p[0]!r},{p[1]!r},{p[2]!r}")
    (folder / "motive.csv").write_text("\n".join(lines) + "\n")
    seeds["gt_motive"] = folder / "motive.csv"
    from scipy.spatial.transform import Rotation
    rv = np.rad2deg(Rotation.from_quat(gt.quat_xyzw[:80]).as_rotvec())
    lines = ["Segments", "200", ",,Subject:cam,,,,,", "Frame,Sub Frame,RX,RY,RZ,TX,TY,TZ",
             ",,deg,deg,deg,mm,mm,mm"]
    for k, (r, p) in enumerate(zip(rv, gt.p_w_b[:80] * 1000)):
        lines.append(f"{k + 1},0,{r[0]:.6f},{r[1]:.6f},{r[2]:.6f},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f}")
    (folder / "vicon.csv").write_text("\n".join(lines) + "\n")
    seeds["gt_vicon"] = folder / "vicon.csv"
    imu = aedat4.read_imu(SHARED / "aedat4" / "davis346.aedat4")
    write_ecd_imu(folder / "imu.txt", imu[:200])
    seeds["imu_ecd"] = folder / "imu.txt"
    lines = ["#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
             "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"]
    for t, g, a in zip(imu.t_us[:200].tolist(), imu.gyro_rad_s.tolist(), imu.accel_m_s2.tolist()):
        lines.append(f"{t * 1000},{g[0]!r},{g[1]!r},{g[2]!r},{a[0]!r},{a[1]!r},{a[2]!r}")
    (folder / "imu_euroc.csv").write_text("\n".join(lines) + "\n")
    seeds["imu_euroc"] = folder / "imu_euroc.csv"
    (folder / "flow.toml").write_text(to_toml(default_options("pca")))
    seeds["toml"] = folder / "flow.toml"
    # ROS bags from the real events, IMU samples and poses
    from rosbags.rosbag2 import StoragePlugin
    from test_rosbag import write_bag
    chunks = [events[i:i + 250] for i in range(0, len(events), 250)]
    gt_short = gt[:40]
    write_bag(folder / "seq.bag", 1, chunks, imu=imu[:60], traj=gt_short)
    seeds["ros1"] = folder / "seq.bag"
    write_bag(folder / "ros2_db3", 2, chunks, imu=imu[:60], traj=gt_short)
    seeds["ros2_db3"] = next((folder / "ros2_db3").glob("*.db3"))
    write_bag(folder / "ros2_mcap", 2, chunks, imu=imu[:60], traj=gt_short,
              storage=StoragePlugin.MCAP)
    seeds["ros2_mcap"] = next((folder / "ros2_mcap").glob("*.mcap"))
    return seeds


# -- what reading a file means, per kind --------------------------------------------------------

def _check_events(src) -> None:
    last = None
    for chunk in src.chunks(4096):
        t = chunk.t
        assert t.dtype == np.int64 and chunk.x.dtype == np.uint16 and chunk.p.dtype == np.int8
        if len(t):
            assert not np.any(t[1:] < t[:-1]), "t decreases inside a chunk"
            assert last is None or t[0] >= last, "t decreases across chunks"
            last = int(t[-1])
        assert np.all(chunk.x < chunk.width) and np.all(chunk.y < chunk.height), "off the sensor"
        assert np.all(np.abs(chunk.p) == 1), "polarity not +-1"


def _check_imu(imu) -> None:
    if imu is None:
        return
    assert not np.any(imu.t_us[1:] < imu.t_us[:-1]), "IMU time decreases"
    assert np.isfinite(imu.gyro_rad_s).all() and np.isfinite(imu.accel_m_s2).all(), "IMU not finite"


def _check_traj(traj) -> None:
    if traj is None:
        return
    assert np.all(traj.t_us[1:] > traj.t_us[:-1]), "pose times do not increase"
    assert np.isfinite(traj.p_w_b).all() and np.isfinite(traj.quat_xyzw).all(), "pose not finite"
    assert np.allclose(np.linalg.norm(traj.quat_xyzw, axis=1), 1.0, atol=1e-6), "not unit quaternions"


def _check_camera(cam) -> None:
    if cam is None:
        return
    assert all(np.isfinite([cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist_coeffs])), "camera not finite"


def _read_sequence(path: Path, **options) -> None:
    from pcaflow.datasets import open_sequence
    seq = open_sequence(path, **options)
    _check_events(seq.events)
    _check_imu(seq.imu)
    _check_traj(seq.groundtruth)
    _check_camera(seq.camera)


def _read_sized(width: int, height: int):
    def read(path: Path) -> None:
        _read_sequence(path, width=width, height=height)
    return read


def _read_module(module: str):
    def read(path: Path) -> None:
        import importlib
        seq = importlib.import_module(f"pcaflow.datasets.formats.{module}").open_sequence(path)
        _check_events(seq.events)
        _check_imu(seq.imu)
        _check_traj(seq.groundtruth)
    return read


def _read_calib(path: Path) -> None:
    from pcaflow.calib import load_calibration
    _check_camera(load_calibration(path))


def _read_traj(fmt: str):
    def read(path: Path) -> None:
        from pcaflow.datasets.registry import read_trajectory
        _check_traj(read_trajectory(path, fmt=fmt, t0_us=1_000_000))
    return read


def _read_imu(reader: str):
    def read(path: Path) -> None:
        from pcaflow.datasets.formats import imu_io
        _check_imu(getattr(imu_io, reader)(path))
    return read


def _read_toml(path: Path) -> None:
    from pcaflow.config import apply_overrides, load_toml
    from pcaflow.flow.run import default_options
    apply_overrides(default_options("pca"), load_toml(path), source=str(path))


@dataclasses.dataclass(frozen=True)
class Kind:
    """An input kind: how to read a mutant and where the mutant goes (its file name)."""

    read: object
    text: bool = False
    #: the mutant replaces this file of a copied seed directory (ROS 2 storage), else stands alone
    in_dir: bool = False


KINDS: dict[str, Kind] = {
    "ecd_txt": Kind(_read_sequence, text=True),
    "ecd_zip": Kind(_read_sequence),
    "hdf5": Kind(_read_sequence),
    "aedat4": Kind(_read_sequence),
    "aedat4_dvx": Kind(_read_sequence),
    "mat_v5": Kind(_read_sequence),
    "mat_v73": Kind(_read_sequence),
    "evt2": Kind(_read_sequence),
    "evt3": Kind(_read_sequence),
    "dat": Kind(_read_sized(480, 360)),  # N-CARS .dat files state no sensor size
    "aedat2": Kind(_read_module("aedat2")),
    "aedat3": Kind(_read_module("aedat3")),
    "ros1": Kind(_read_sequence),
    "ros2_db3": Kind(_read_sequence, in_dir=True),
    "ros2_mcap": Kind(_read_sequence, in_dir=True),
    "calib_ecd": Kind(_read_calib, text=True),
    "calib_kalibr": Kind(_read_calib, text=True),
    "calib_ros": Kind(_read_calib, text=True),
    "calib_opencv": Kind(_read_calib, text=True),
    "gt_ecd": Kind(_read_traj("ecd"), text=True),
    "gt_tum": Kind(_read_traj("tum"), text=True),
    "gt_euroc": Kind(_read_traj("euroc"), text=True),
    "gt_motive": Kind(_read_traj("motive"), text=True),
    "gt_vicon": Kind(_read_traj("vicon"), text=True),
    "imu_ecd": Kind(_read_imu("read_ecd_imu"), text=True),
    "imu_euroc": Kind(_read_imu("read_euroc_imu"), text=True),
    "toml": Kind(_read_toml, text=True),
}


# -- the mutator --------------------------------------------------------------------------------

_BOUNDARY = [b"\x00", b"\xff", b"\x7f", b"\x80", b"\xff\xff\xff\xff", b"\x00\x00\x00\x80",
             b"\xff\xff\xff\x7f", b"\x00\x00\x00\x00\x00\x00\x00\x80", b"\xff" * 8]
_EXTREME_TOKENS = [b"1e308", b"-1e308", b"1e-300", b"nan", b"inf", b"-1", b"0", b"-0.5",
                   b"9223372036854775807", b"9999999999999.999999", b"65536", b"4294967296",
                   b"1e300", b"-50000", b"abc", b"", b"\xff\xfe", b"[", b'"', b"{}"]
_NUMBER = re.compile(rb"-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?")


def mutate(data: bytes, rng: np.random.Generator, text: bool) -> bytes:
    """One mutant of ``data``: 1-3 random edits (the kinds listed in the module docstring)."""
    buf = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        n = len(buf)
        op = int(rng.integers(0, 8 if text else 7))
        pos = int(rng.integers(0, max(n, 1)))
        if op == 0 and n:  # bit flips
            for _ in range(int(rng.integers(1, 9))):
                i = int(rng.integers(0, n))
                buf[i] ^= 1 << int(rng.integers(0, 8))
        elif op == 1 and n:  # overwrite with random bytes
            k = int(rng.integers(1, 17))
            buf[pos:pos + k] = rng.integers(0, 256, k, dtype=np.uint8).tobytes()
        elif op == 2 and n:  # overwrite with a boundary value
            v = _BOUNDARY[int(rng.integers(0, len(_BOUNDARY)))]
            buf[pos:pos + len(v)] = v
        elif op == 3:  # truncate
            del buf[pos:]
        elif op == 4:  # insert random bytes
            k = int(rng.integers(1, 33))
            buf[pos:pos] = rng.integers(0, 256, k, dtype=np.uint8).tobytes()
        elif op == 5 and n:  # delete a span
            del buf[pos:pos + int(rng.integers(1, 65))]
        elif op == 6 and n:  # duplicate a span
            k = int(rng.integers(1, 257))
            buf[pos:pos] = buf[pos:pos + k]
        elif op == 7:  # replace a number token by an extreme one
            numbers = list(_NUMBER.finditer(bytes(buf)))
            if numbers:
                m = numbers[int(rng.integers(0, len(numbers)))]
                buf[m.start():m.end()] = _EXTREME_TOKENS[int(rng.integers(0, len(_EXTREME_TOKENS)))]
    return bytes(buf)


# -- running mutants ----------------------------------------------------------------------------

@dataclasses.dataclass
class Outcome:
    kind: str
    index: int
    result: str            # "accepted", "error", "escaped", "invariant", "hang", "warning"
    message: str = ""
    one_line: bool = True
    positioned: bool = True


class _Hang(BaseException):
    pass


def _alarm(signum, frame):
    raise _Hang()


def has_position(exc: PcaflowError) -> bool:
    if isinstance(exc, FileFormatError) and exc.position:
        return True
    return bool(_POSITION.search(str(exc)))


def run_one(kind: str, seed_path: Path, data: bytes, index: int, work: Path) -> Outcome:
    """Write mutant ``data`` of ``kind`` under ``work`` and read it."""
    import shutil
    spec = KINDS[kind]
    case = work / f"{kind}-{index}"
    case.mkdir(parents=True)
    if spec.in_dir:
        shutil.copytree(seed_path.parent, case / "bag")
        (case / "bag" / seed_path.name).write_bytes(data)
        target = case / "bag"
    else:
        sub = case / seed_path.parent.name if seed_path.name == "events.txt" else case
        sub.mkdir(exist_ok=True)
        target = sub / seed_path.name
        target.write_bytes(data)
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(HANG_S)
    caught = warnings.catch_warnings(record=True)
    seen = caught.__enter__()
    warnings.simplefilter("always")
    try:
        spec.read(target)
        out = Outcome(kind, index, "accepted")
    except PcaflowError as exc:
        msg = str(exc)
        out = Outcome(kind, index, "error", msg, "\n" not in msg, has_position(exc))
    except AssertionError as exc:
        out = Outcome(kind, index, "invariant", str(exc))
    except _Hang:
        out = Outcome(kind, index, "hang")
    except BaseException as exc:  # noqa: BLE001 - classifying what escapes is the point
        if isinstance(exc, (KeyboardInterrupt, SystemExit)):
            raise
        out = Outcome(kind, index, "escaped", f"{type(exc).__module__}.{type(exc).__name__}: "
                      f"{' '.join(str(exc).split())[:200]}")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
        caught.__exit__(None, None, None)
        shutil.rmtree(case, ignore_errors=True)
    if seen and out.result in ("accepted", "error"):
        w = seen[0]
        out = Outcome(kind, index, "warning", f"{w.category.__name__}: {w.message} "
                      f"({os.path.basename(w.filename)}:{w.lineno}); then {out.result} "
                      f"{out.message[:120]}")
    return out


def campaign(kind: str, seed_path: Path, n: int, seed: int, work: Path) -> list[Outcome]:
    rng = np.random.default_rng([seed, sum(kind.encode())])
    data = seed_path.read_bytes()
    return [run_one(kind, seed_path, mutate(data, rng, KINDS[kind].text), i, work)
            for i in range(n)]


def _failures(outcomes: list[Outcome]) -> list[Outcome]:
    return [o for o in outcomes if o.result in ("escaped", "invariant", "hang", "warning")
            or not o.one_line]


# -- tests --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def seeds(shared_data, tmp_path_factory) -> dict[str, Path]:
    return build_seeds(tmp_path_factory.mktemp("fuzz_seeds"))


def test_every_seed_is_accepted(seeds):
    """The unmutated seeds read cleanly, so the mutants start from valid files."""
    for kind, path in seeds.items():
        KINDS[kind].read(path if not KINDS[kind].in_dir else path.parent)


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_mutants_end_cleanly(seeds, kind, tmp_path):
    if kind not in seeds:
        pytest.skip(f"no seed for {kind}")
    outcomes = campaign(kind, seeds[kind], SMALL_BUDGET, seed=0, work=tmp_path)
    bad = _failures(outcomes)
    assert not bad, "\n".join(f"{o.kind} #{o.index}: {o.result} {o.message}" for o in bad)
    # the mutator must reach the parser: most mutants of a seed are refused, not all accepted
    assert Counter(o.result for o in outcomes)["error"] > 0


def test_mutator_is_deterministic():
    data = bytes(range(256)) * 4
    a = [mutate(data, np.random.default_rng(s), False) for s in range(20)]
    b = [mutate(data, np.random.default_rng(s), False) for s in range(20)]
    assert a == b and len(set(a)) > 15


# -- the large campaign (make fuzz) -------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="pcaflow mutation fuzzing campaign")
    ap.add_argument("--mutants", type=int, default=1000, help="mutants per input kind")
    ap.add_argument("--seed", type=int, default=1, help="campaign seed (default: %(default)s)")
    ap.add_argument("--kinds", default=None, help="comma-separated kinds (default: all)")
    ap.add_argument("--show", type=int, default=5, help="failures shown per kind")
    args = ap.parse_args(argv)
    if not SHARED.is_dir():
        print(f"fuzz: the real recordings folder {SHARED} is absent", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="pcaflow-fuzz-") as tmp:
        seeds = build_seeds(Path(tmp) / "seeds")
        kinds = args.kinds.split(",") if args.kinds else sorted(seeds)
        total = Counter()
        failed = 0
        print(f"{'kind':<14}{'mutants':>8}{'accepted':>9}{'errors':>8}{'w/ pos':>8}"
              f"{'escaped':>8}{'invar.':>7}{'hangs':>6}{'warn.':>6}{'s':>7}")
        for kind in kinds:
            t0 = time.monotonic()
            outs = campaign(kind, seeds[kind], args.mutants, args.seed, Path(tmp) / "work")
            c = Counter(o.result for o in outs)
            pos = sum(o.positioned for o in outs if o.result == "error")
            total.update(c)
            total["positioned"] += pos
            print(f"{kind:<14}{len(outs):>8}{c['accepted']:>9}{c['error']:>8}{pos:>8}"
                  f"{c['escaped']:>8}{c['invariant']:>7}{c['hang']:>6}{c['warning']:>6}"
                  f"{time.monotonic() - t0:>7.1f}", flush=True)
            bad = _failures(outs)
            failed += len(bad)
            for o in bad[:args.show]:
                print(f"    #{o.index} {o.result}: {o.message}")
            for o in [o for o in outs if o.result == "error" and not o.positioned][:args.show]:
                print(f"    #{o.index} no position: {o.message[:160]}")
        n = sum(total[k] for k in ("accepted", "error", "escaped", "invariant", "hang", "warning"))
        share = 100 * total["positioned"] / max(total["error"], 1)
        print(f"total: {n} mutants, {total['accepted']} accepted, {total['error']} clean errors "
              f"({share:.1f} % with a position), {total['escaped']} escaped, "
              f"{total['invariant']} broken invariants, {total['hang']} hangs, "
              f"{total['warning']} with a warning")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
