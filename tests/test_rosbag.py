"""ROS bags: bags written by rosbags' own ROS 1 / ROS 2 writers from known values, read back."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from pcaflow.datasets import registry

from pcaflow.datasets.formats import rosbag
from pcaflow.datasets.events import EventArray
from pcaflow.datasets.imu import ImuSamples
from pcaflow.datasets.trajectory import Trajectory
from pcaflow.errors import EventFileError, TrajectoryError

T0_US = 1_600_000_000_123_456
STORES = {1: rosbag.typestore(1), 2: rosbag.typestore(2)}


# -- building messages and bags ------------------------------------------------------------------

def _time(store, t_us):
    sec, us = divmod(int(t_us), 1_000_000)
    return store.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=us * 1000)


def _header(store, version, t_us, frame_id="cam", seq=0):
    kw = dict(stamp=_time(store, t_us), frame_id=frame_id)
    if version == 1:
        kw["seq"] = seq
    return store.types["std_msgs/msg/Header"](**kw)


def event_array_msg(store, version, ev: EventArray, frame_id="dvs", size=None):
    Event = store.types[rosbag.EVENT_TYPE]
    events = [Event(x=int(x), y=int(y), ts=_time(store, t), polarity=bool(p > 0))
              for t, x, y, p in zip(ev.t, ev.x, ev.y, ev.p)]
    w, h = size or (ev.width, ev.height)
    stamp = int(ev.t[0]) if len(ev) else T0_US
    return store.types[rosbag.EVENT_ARRAY_TYPE](header=_header(store, version, stamp, frame_id),
                                               height=h, width=w, events=events)


def serialize(store, version, msg, typename, little_endian=True):
    if version == 1:
        return store.serialize_ros1(msg, typename)
    return store.serialize_cdr(msg, typename, little_endian=little_endian)


def imu_msg(store, version, t_us, gyro, accel):
    V = store.types["geometry_msgs/msg/Vector3"]
    return store.types[rosbag.IMU_TYPE](
        header=_header(store, version, t_us, "imu"),
        orientation=store.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.zeros(9), angular_velocity=V(x=gyro[0], y=gyro[1], z=gyro[2]),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=V(x=accel[0], y=accel[1], z=accel[2]),
        linear_acceleration_covariance=np.zeros(9))


def pose_msg(store, version, t_us, p, q):
    P = store.types["geometry_msgs/msg/Pose"]
    return store.types[rosbag.POSE_TYPE](
        header=_header(store, version, t_us, "mocap_world"),
        pose=P(position=store.types["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
               orientation=store.types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))


def known_data(seed=0, n_msgs=6, width=240, height=180):
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 400, n_msgs)
    counts[2] = 0  # a message with no events
    n = int(counts.sum())
    t = T0_US + np.sort(rng.integers(0, 200_000, n))
    ev = EventArray.from_arrays(t, rng.integers(0, width, n), rng.integers(0, height, n),
                                rng.choice([-1, 1], n), width, height)
    bounds = np.concatenate([[0], np.cumsum(counts)])
    chunks = [ev[int(a):int(b)] for a, b in zip(bounds[:-1], bounds[1:])]
    m = 50
    imu = ImuSamples(T0_US + np.arange(m) * 1000, rng.normal(size=(m, 3)),
                     rng.normal(size=(m, 3)) + [0, 0, 9.81])
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    traj = Trajectory(T0_US + np.arange(20) * 10_000 + 7, rng.normal(size=(20, 3)), q)
    return ev, chunks, imu, traj


def write_bag(path, version, chunks, *, imu=None, traj=None, storage=StoragePlugin.SQLITE3,
              topic="/dvs/events", extra=(), store=None, raw_messages=None):
    """Write a bag with rosbags' own writer. ``extra``: (topic, msgtype, [(t_ns, bytes)])."""
    store = store or STORES[version]
    writer = Writer1(path) if version == 1 else Writer2(path, version=9, storage_plugin=storage)
    with writer as w:
        def conn(t, typ):
            return w.add_connection(t, typ, typestore=store)
        if chunks is not None:
            c = conn(topic, rosbag.EVENT_ARRAY_TYPE)
            for k, ch in enumerate(chunks):
                data = serialize(store, version, event_array_msg(store, version, ch),
                                 rosbag.EVENT_ARRAY_TYPE)
                w.write(c, (T0_US + k * 1000) * 1000, data)
            for k, data in (raw_messages or []):
                w.write(c, (T0_US + 10**6 + k) * 1000, data)
        if imu is not None:
            c = conn("/dvs/imu", rosbag.IMU_TYPE)
            # bag (receive) time follows the write order; header stamps are the sensor's
            for k, (t, g, a) in enumerate(zip(imu.t_us, imu.gyro_rad_s, imu.accel_m_s2)):
                msg = imu_msg(store, version, t, g, a)
                w.write(c, (T0_US + k * 1000) * 1000,
                        serialize(store, version, msg, rosbag.IMU_TYPE))
        if traj is not None:
            c = conn("/optitrack/davis", rosbag.POSE_TYPE)
            for k, (t, p, q) in enumerate(zip(traj.t_us, traj.p_w_b, traj.quat_xyzw)):
                msg = pose_msg(store, version, t, p, q)
                w.write(c, (T0_US + k * 1000) * 1000,
                        serialize(store, version, msg, rosbag.POSE_TYPE))
        for t, typ, msgs in extra:
            c = conn(t, typ)
            for t_ns, data in msgs:
                w.write(c, t_ns, data)
    return path


def event_bytes(version, ev, **kw):
    store = STORES[version]
    return serialize(store, version, event_array_msg(store, version, ev, **kw), rosbag.EVENT_ARRAY_TYPE)


# -- round trips -----------------------------------------------------------------------------------

BAG_KINDS = [(1, None, "bag"), (2, StoragePlugin.SQLITE3, "db3"), (2, StoragePlugin.MCAP, "mcap")]


@pytest.mark.parametrize("version, storage, kind", BAG_KINDS)
def test_round_trip_events_imu_poses(tmp_path, version, storage, kind):
    ev, chunks, imu, traj = known_data()
    path = tmp_path / ("rec.bag" if version == 1 else "rec")
    write_bag(path, version, chunks, imu=imu, traj=traj, storage=storage)
    seq = registry.open_sequence(path)
    src = seq.events
    assert isinstance(src, rosbag.RosbagSource)
    assert src.fast and src.ros_version == version
    assert (src.width, src.height) == (240, 180)
    assert src.read().equals(ev)
    assert np.array_equal(seq.imu.t_us, imu.t_us)
    assert np.array_equal(seq.imu.gyro_rad_s, imu.gyro_rad_s)
    assert np.array_equal(seq.imu.accel_m_s2, imu.accel_m_s2)
    assert np.array_equal(seq.groundtruth.t_us, traj.t_us)
    assert np.array_equal(seq.groundtruth.p_w_b, traj.p_w_b)
    assert np.array_equal(seq.groundtruth.quat_xyzw, traj.quat_xyzw)
    assert seq.extra["events_topic"] == "/dvs/events"
    assert seq.extra["imu_topic"] == "/dvs/imu" and seq.extra["pose_topic"] == "/optitrack/davis"
    assert seq.extra["groundtruth_frame_id"] == "mocap_world"
    assert seq.imu.info["topic"] == "/dvs/imu" and seq.groundtruth.info["frame_id"] == "mocap_world"
    if version == 2:  # the storage file opens too: inside its bag folder, and on its own
        storage_file = next(path.glob(f"*.{kind}"))
        assert registry.open_events(storage_file).read().equals(ev)
        alone = tmp_path / f"alone.{kind}"
        alone.write_bytes(storage_file.read_bytes())
        assert rosbag.open_sequence(alone).groundtruth.t_us.tolist() == traj.t_us.tolist()


def test_chunking_does_not_change_the_stream(tmp_path):
    ev, chunks, _, _ = known_data(seed=4, n_msgs=12)
    path = write_bag(tmp_path / "c.bag", 1, chunks)
    parts = list(rosbag.open_events(path).chunks(max_events=123))
    assert all(len(c) == 123 for c in parts[:-1])
    assert EventArray.concatenate(parts).equals(ev)


def test_sequence_without_imu_or_poses(tmp_path):
    ev, chunks, _, _ = known_data()
    seq = rosbag.open_sequence(write_bag(tmp_path / "e.bag", 1, chunks))
    assert seq.imu is None and seq.groundtruth is None and seq.extra["imu_topic"] is None


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 60), frame=st.text(max_size=7),
       version=st.sampled_from([1, 2]), little=st.booleans())
def test_numpy_decoders_agree_with_rosbags_deserializer(seed, n, frame, version, little):
    """The fast decoders against rosbags' generic deserializer (the reference)."""
    rng = np.random.default_rng(seed)
    ev = EventArray.from_arrays(rng.integers(0, 2**31 - 1, n) * 1_000_000 + rng.integers(0, 10**6, n),
                                rng.integers(0, 65536, n), rng.integers(0, 65536, n),
                                rng.choice([-1, 1], n), 65535, 65535)
    store = STORES[version]
    msg = event_array_msg(store, version, ev, frame_id=frame, size=(346, 260))
    raw = bytes(serialize(store, version, msg, rosbag.EVENT_ARRAY_TYPE, little_endian=little))
    fast = (rosbag.decode_event_array_ros1 if version == 1 else rosbag.decode_event_array_cdr)(raw)
    deser = store.deserialize_ros1 if version == 1 else store.deserialize_cdr
    ref = rosbag.decode_event_array_generic(deser(raw, rosbag.EVENT_ARRAY_TYPE))
    assert fast[1:] == ref[1:] == (346, 260)
    for a, b, want in zip(fast[0], ref[0], (ev.t, ev.x, ev.y, ev.p)):
        assert a.dtype == b.dtype and np.array_equal(a, b) and np.array_equal(a, want)


def test_other_event_definition_goes_through_the_generic_decoder(tmp_path):
    """A bag whose embedded EventArray definition differs is still read, field by field."""
    store = get_typestore(Stores.ROS1_NOETIC)
    store.register(get_types_from_msg(rosbag.DVS_EVENT_MSG, rosbag.EVENT_TYPE))
    store.register(get_types_from_msg(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring camera\n"
        "dvs_msgs/Event[] events\n", rosbag.EVENT_ARRAY_TYPE))
    ev, chunks, _, _ = known_data(seed=2)
    Event = store.types[rosbag.EVENT_TYPE]
    path = tmp_path / "other.bag"
    with Writer1(path) as w:
        c = w.add_connection("/events", rosbag.EVENT_ARRAY_TYPE, typestore=store)
        for k, ch in enumerate(chunks):
            msg = store.types[rosbag.EVENT_ARRAY_TYPE](
                header=_header(store, 1, T0_US), height=180, width=240, camera="left",
                events=[Event(x=int(x), y=int(y), ts=_time(store, t), polarity=bool(p > 0))
                        for t, x, y, p in zip(ch.t, ch.x, ch.y, ch.p)])
            w.write(c, T0_US * 1000 + k, store.serialize_ros1(msg, rosbag.EVENT_ARRAY_TYPE))
    src = rosbag.open_events(path)
    assert not src.fast and src.metadata()["decoder"] == "rosbags"
    assert src.read().equals(ev)


# -- topic choice ------------------------------------------------------------------------------------

def test_topic_choice(tmp_path):
    ev, chunks, imu, _ = known_data()
    other = ev[:50]
    extra = [("/cam1/events", rosbag.EVENT_ARRAY_TYPE, [(T0_US * 1000, event_bytes(1, other))]),
             ("/imu2", rosbag.IMU_TYPE, [(T0_US * 1000, serialize(
                 STORES[1], 1, imu_msg(STORES[1], 1, T0_US, [1, 2, 3], [4, 5, 6]), rosbag.IMU_TYPE))])]
    path = write_bag(tmp_path / "two.bag", 1, chunks, imu=imu, extra=extra)
    assert rosbag.open_events(path).topic == "/dvs/events"
    src = rosbag.open_events(path, events_topic="/cam1/events")
    assert src.read().equals(other)
    seq = rosbag.open_sequence(path, imu_topic="/imu2")
    assert len(seq.imu) == 1 and seq.imu.gyro_rad_s.tolist() == [[1, 2, 3]]
    with pytest.raises(EventFileError, match="no topic '/nope'.*/cam1/events"):
        rosbag.open_events(path, events_topic="/nope")
    with pytest.raises(EventFileError, match="has type sensor_msgs/msg/Imu"):
        rosbag.open_events(path, events_topic="/imu2")
    with pytest.raises(TrajectoryError, match="no topic '/gt'"):
        rosbag.open_sequence(path, pose_topic="/gt")


def test_bag_without_event_topic(tmp_path):
    _, _, imu, _ = known_data()
    path = write_bag(tmp_path / "imu_only.bag", 1, None, imu=imu)
    with pytest.raises(EventFileError, match="has no dvs_msgs/msg/EventArray topic.*/dvs/imu") as info:
        rosbag.open_events(path)
    assert str(path) in str(info.value)


def test_empty_event_topic(tmp_path):
    path = write_bag(tmp_path / "empty_topic.bag", 1, [])
    with pytest.raises(EventFileError, match="no messages.*give width and height"):
        rosbag.open_events(path)
    src = rosbag.open_events(path, width=240, height=180)
    assert len(src.read()) == 0


# -- bad bags --------------------------------------------------------------------------------------

@pytest.mark.parametrize("fraction", [0.2, 0.6, 0.99])
def test_truncated_ros1_bag(tmp_path, fraction):
    _, chunks, imu, traj = known_data()
    path = write_bag(tmp_path / "full.bag", 1, chunks, imu=imu, traj=traj)
    data = path.read_bytes()
    bad = tmp_path / "cut.bag"
    bad.write_bytes(data[:int(len(data) * fraction)])
    with pytest.raises(EventFileError) as info:
        rosbag.open_sequence(bad).events.read()
    assert str(bad) in str(info.value)


@pytest.mark.parametrize("storage, suffix", [(StoragePlugin.SQLITE3, "db3"),
                                             (StoragePlugin.MCAP, "mcap")])
def test_truncated_ros2_storage(tmp_path, storage, suffix):
    _, chunks, _, _ = known_data()
    path = write_bag(tmp_path / "full", 2, chunks, storage=storage)
    f = next(path.glob(f"*.{suffix}"))
    data = f.read_bytes()
    f.write_bytes(data[:len(data) // 2])
    with pytest.raises(EventFileError) as info:
        rosbag.open_events(path).read()
    assert str(path) in str(info.value)


def test_garbage_and_empty_files(tmp_path):
    rng = np.random.default_rng(5)
    for name in ("garbage.bag", "garbage.mcap", "garbage.db3"):
        bad = tmp_path / name
        bad.write_bytes(rng.integers(0, 256, 3000, dtype=np.uint8).tobytes())
        expected = "not a ROS 1 bag" if name.endswith(".bag") else "cannot open ROS bag"
        with pytest.raises(EventFileError, match=expected) as info:
            rosbag.open_events(bad)
        assert str(bad) in str(info.value)
    bad = tmp_path / "garbage_after_magic.bag"
    bad.write_bytes(rosbag.ROS1_MAGIC + rng.integers(0, 256, 3000, dtype=np.uint8).tobytes())
    with pytest.raises(EventFileError, match="cannot open ROS bag"):
        rosbag.open_events(bad)
    empty = tmp_path / "empty.bag"
    empty.write_bytes(b"")
    with pytest.raises(EventFileError, match="empty"):
        rosbag.open_events(empty)


def test_malformed_message_names_topic_and_message(tmp_path):
    ev, chunks, _, _ = known_data()
    good = bytes(event_bytes(1, ev[:10]))
    path = write_bag(tmp_path / "bad_msg.bag", 1, chunks[:3], raw_messages=[(0, good[:-5])])
    with pytest.raises(EventFileError, match="malformed dvs_msgs/msg/EventArray") as info:
        rosbag.open_events(path).read()
    assert info.value.position.startswith("topic /dvs/events message #3 ")


def test_timestamps_backwards(tmp_path):
    ev, chunks, _, _ = known_data()
    swapped = [chunks[0], chunks[3], chunks[1], chunks[4], chunks[5]]
    path = write_bag(tmp_path / "back.bag", 1, swapped)
    with pytest.raises(EventFileError, match="earlier than the previous") as info:
        rosbag.open_events(path).read()
    assert info.value.position.startswith("topic /dvs/events message #2 ")
    assert "event #0 of that message" in info.value.position
    src = rosbag.open_events(path, sort=True)
    back = src.read()
    keep = np.concatenate([c.t for c in swapped])
    assert np.array_equal(back.t, np.sort(keep))
    assert src.repairs["sorted_out_of_order"] > 0


def test_off_sensor_and_inconsistent_size(tmp_path):
    ev, chunks, _, _ = known_data()
    path = write_bag(tmp_path / "off.bag", 1, chunks)
    with pytest.raises(EventFileError, match="outside the 100x180 sensor") as info:
        rosbag.open_events(path, width=100).read()
    assert info.value.position.startswith("topic /dvs/events message #0 ")
    src = rosbag.open_events(path, width=100, drop_off_sensor=True)
    assert len(src.read()) == int(np.count_nonzero(ev.x < 100))
    assert src.repairs["dropped_off_sensor"] == int(np.count_nonzero(ev.x >= 100))
    odd = bytes(event_bytes(1, ev[:5], size=(320, 240)))
    path = write_bag(tmp_path / "sizes.bag", 1, chunks[:2], raw_messages=[(0, odd)])
    with pytest.raises(EventFileError, match="declares sensor size 320x240, the first one 240x180"):
        rosbag.open_events(path).read()


def test_imu_and_pose_errors(tmp_path):
    _, chunks, imu, traj = known_data()
    back = ImuSamples(imu.t_us[::-1], imu.gyro_rad_s, imu.accel_m_s2)
    path = write_bag(tmp_path / "imu_back.bag", 1, chunks, imu=back)
    with pytest.raises(TrajectoryError, match="stamps must not decrease") as info:
        rosbag.open_sequence(path)
    assert info.value.position == "topic /dvs/imu message #1"
    bad_q = Trajectory(traj.t_us, traj.p_w_b, traj.quat_xyzw * 2)
    path = write_bag(tmp_path / "pose_q.bag", 1, chunks, traj=bad_q)
    with pytest.raises(TrajectoryError, match="unit quaternion") as info:
        rosbag.open_sequence(path)
    assert info.value.position == "topic /optitrack/davis message #0"
    gyro = imu.gyro_rad_s.copy()
    gyro[3, 1] = np.nan
    path = write_bag(tmp_path / "imu_nan.bag", 1, chunks,
                     imu=ImuSamples(imu.t_us, gyro, imu.accel_m_s2))
    with pytest.raises(TrajectoryError, match="not finite") as info:
        rosbag.open_sequence(path)
    assert str(path) in str(info.value)
