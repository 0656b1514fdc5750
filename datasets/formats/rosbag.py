"""ROS bags (ROS 1 ``.bag``; ROS 2 bag directories with ``metadata.yaml``, ``.db3``, ``.mcap``).

Read through ``rosbags`` (no ROS installation). Messages understood:

* ``dvs_msgs/EventArray`` (rpg_dvs_ros): ``header``, ``uint32 height``, ``uint32 width``,
  ``dvs_msgs/Event[] events`` with ``Event`` = ``uint16 x``, ``uint16 y``, ``time ts``,
  ``bool polarity``. Event time ``t_us = ts.sec * 1e6 + ts.nanosec // 1000`` (sub-microsecond
  parts are truncated); polarity True -> +1, False -> -1. The sensor size is the first message's
  ``width`` x ``height`` unless given. The type is registered from its message definition
  (:func:`typestore`); bags whose embedded definition is the canonical one are decoded straight
  from the serialized bytes with numpy (ROS 1 and CDR, both byte orders), others through the
  ``rosbags`` deserializer.
* ``sensor_msgs/Imu`` -> :class:`ImuSamples` (``header.stamp``; angular velocity rad/s, linear
  acceleration m/s^2, as ROS defines them; orientation and covariances are not kept).
* ``geometry_msgs/PoseStamped`` (motion capture) -> :class:`Trajectory` (``header.stamp``,
  position m, orientation quaternion x y z w: the pose of the tracked body in ``header.frame_id``).

Topic choice: by default the first topic of each type, in the bag's connection order; keyword
options ``events_topic=``, ``imu_topic=``, ``pose_topic=`` name others. A bag without an event
topic is an error; a topic with no messages gives zero events when ``width`` and ``height`` are
given, and is an error otherwise (the sensor size is unknown).
"""

from __future__ import annotations

import contextlib
import os
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from pcaflow.datasets.events import EventArray, EventSource
from pcaflow.datasets.imu import ImuSamples
from pcaflow.datasets.sequence import Sequence
from pcaflow.datasets.trajectory import Trajectory
from pcaflow.datasets.formats.text_table import POSITION_LIMIT_M
from pcaflow.errors import EventFileError, PcaflowError, TrajectoryError, relayed

ROS1_MAGIC = b"#ROSBAG V2.0\n"
EVENT_ARRAY_TYPE = "dvs_msgs/msg/EventArray"
EVENT_TYPE = "dvs_msgs/msg/Event"
IMU_TYPE = "sensor_msgs/msg/Imu"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"

#: Message definitions of rpg_dvs_ros (``dvs_msgs/msg/Event.msg``, ``EventArray.msg``).
DVS_EVENT_MSG = "uint16 x\nuint16 y\ntime ts\nbool polarity\n"
DVS_EVENT_ARRAY_MSG = "std_msgs/Header header\nuint32 height\nuint32 width\ndvs_msgs/Event[] events\n"

_DVS_TYPES = {**get_types_from_msg(DVS_EVENT_MSG, EVENT_TYPE),
              **get_types_from_msg(DVS_EVENT_ARRAY_MSG, EVENT_ARRAY_TYPE)}

# one serialized dvs_msgs/Event: ROS 1 packs fields; CDR aligns each to its size (relative to the
# payload after the 4-byte encapsulation header). An event array starts 4-aligned (after its
# uint32 length), so event 0 is packed (13 bytes + 1 pad) and events 1.. are 16 bytes each:
# x, y, 2 pad, sec, nanosec, polarity, 1 pad.
_ROS1_EVENT = np.dtype([("x", "<u2"), ("y", "<u2"), ("sec", "<u4"), ("nsec", "<u4"), ("p", "u1")])


def _cdr_dtypes(e: str) -> tuple[np.dtype, np.dtype]:
    first = np.dtype([("x", e + "u2"), ("y", e + "u2"), ("sec", e + "i4"), ("nsec", e + "u4"),
                      ("p", "u1")])
    rest = np.dtype({"names": ["x", "y", "sec", "nsec", "p"],
                     "formats": [e + "u2", e + "u2", e + "i4", e + "u4", "u1"],
                     "offsets": [0, 2, 6, 10, 14], "itemsize": 16})
    return first, rest


_CDR = {"<": _cdr_dtypes("<"), ">": _cdr_dtypes(">")}


def typestore(ros_version: int = 1):
    """A ``rosbags`` typestore (ROS 1 Noetic or ROS 2 Humble) with ``dvs_msgs`` registered."""
    store = get_typestore(Stores.ROS1_NOETIC if ros_version == 1 else Stores.ROS2_HUMBLE)
    store.register(_DVS_TYPES)
    return store


_CANONICAL = {1: typestore(1), 2: typestore(2)}
_CHECKED_TYPES = (EVENT_ARRAY_TYPE, EVENT_TYPE, "std_msgs/msg/Header", "builtin_interfaces/msg/Time")


def _events_from_fields(x, y, sec, nsec, p) -> tuple[np.ndarray, ...]:
    t = sec.astype(np.int64) * 1_000_000 + (nsec // 1000).astype(np.int64)
    return t, x.astype(np.uint16), y.astype(np.uint16), np.where(p != 0, 1, -1).astype(np.int8)


def decode_event_array_ros1(raw: bytes | memoryview) -> tuple[tuple[np.ndarray, ...], int, int]:
    """``((t_us, x, y, p), width, height)`` of a ROS 1 serialized ``dvs_msgs/EventArray``.

    Raises ValueError if the byte count does not match the layout.
    """
    buf = memoryview(raw)
    try:
        (slen,) = struct.unpack_from("<I", buf, 12)  # after seq, stamp.sec, stamp.nsec
        off = 16 + slen
        height, width, n = struct.unpack_from("<III", buf, off)
    except struct.error as err:
        raise ValueError(f"message too short for a dvs_msgs/EventArray ({len(buf)} bytes)") from err
    off += 12
    if len(buf) != off + 13 * n:
        raise ValueError(f"message has {len(buf)} bytes, its {n} events need {off + 13 * n}")
    a = np.frombuffer(buf, _ROS1_EVENT, count=n, offset=off)
    return _events_from_fields(a["x"], a["y"], a["sec"], a["nsec"], a["p"]), width, height


def decode_event_array_cdr(raw: bytes | memoryview) -> tuple[tuple[np.ndarray, ...], int, int]:
    """``((t_us, x, y, p), width, height)`` of a CDR (ROS 2) serialized ``dvs_msgs/EventArray``.

    Raises ValueError if the encapsulation or the byte count does not match the layout.
    """
    buf = memoryview(raw)
    if len(buf) < 4 or buf[0] != 0 or buf[1] not in (0, 1):
        raise ValueError("not a plain CDR message (encapsulation header)")
    e = "<" if buf[1] == 1 else ">"
    body = buf[4:]
    try:
        (slen,) = struct.unpack_from(e + "I", body, 8)  # after stamp.sec, stamp.nanosec
        off = 12 + slen
        off += -off % 4
        height, width, n = struct.unpack_from(e + "III", body, off)
    except struct.error as err:
        raise ValueError(f"message too short for a dvs_msgs/EventArray ({len(buf)} bytes)") from err
    off += 12
    need = off + (13 + 16 * (n - 1) if n else 0)
    if not need <= len(body) <= need + 3:  # writers may pad the message to 4 bytes
        raise ValueError(f"message has {len(body)} payload bytes, its {n} events need {need}")
    first, rest = _CDR[e]
    if n == 0:
        fields = [np.empty(0, first[k]) for k in ("x", "y", "sec", "nsec", "p")]
        return _events_from_fields(*fields), width, height
    a0 = np.frombuffer(body, first, count=1, offset=off)
    tail = bytes(body[off + 14:need]) + b"\0"  # the last event has no trailing pad byte
    a1 = np.frombuffer(tail, rest, count=n - 1)
    fields = [np.concatenate([a0[k], a1[k]]) for k in ("x", "y", "sec", "nsec", "p")]
    return _events_from_fields(*fields), width, height


def decode_event_array_generic(msg) -> tuple[tuple[np.ndarray, ...], int, int]:
    """The same from a message deserialized by ``rosbags`` (any definition with these fields)."""
    ev = msg.events
    fields = (np.fromiter((e.x for e in ev), np.int64, len(ev)),
              np.fromiter((e.y for e in ev), np.int64, len(ev)),
              np.fromiter((e.ts.sec for e in ev), np.int64, len(ev)),
              np.fromiter((e.ts.nanosec for e in ev), np.int64, len(ev)),
              np.fromiter((bool(e.polarity) for e in ev), np.uint8, len(ev)))
    return _events_from_fields(*fields), int(msg.width), int(msg.height)


def stamp_us(stamp) -> int:
    """ROS time (sec, nanosec) -> int64 microseconds, sub-microsecond part truncated."""
    return int(stamp.sec) * 1_000_000 + int(stamp.nanosec) // 1000


# -- opening ------------------------------------------------------------------------------------

def _bag_path(path: Path) -> Path:
    if path.suffix.lower() in (".db3", ".mcap") and (path.parent / "metadata.yaml").exists():
        return path.parent  # the whole ROS 2 bag, with its metadata (and any split files)
    return path


@contextlib.contextmanager
def _open_bag(path: str) -> Iterator[AnyReader]:
    p = Path(path)
    if not p.exists():
        raise EventFileError(path, "no such file or directory")
    if p.is_file() and p.stat().st_size == 0:
        raise EventFileError(path, "file is empty (0 bytes)", position="byte 0")
    ros1 = p.suffix.lower() == ".bag"
    if ros1:
        with open(p, "rb") as f:
            head = f.read(len(ROS1_MAGIC))
        if head != ROS1_MAGIC:
            raise EventFileError(path, f"not a ROS 1 bag version 2.0: does not start with "
                                 f"{ROS1_MAGIC!r}", position="byte 0")
    try:
        reader = AnyReader([_bag_path(p)], default_typestore=_CANONICAL[2])
        reader.open()
    except Exception as err:  # rosbags raises its own errors, sqlite3 / mcap / OS errors
        hint = " (cut short? `rosbag reindex` may recover a ROS 1 bag)" if ros1 else ""
        raise EventFileError(path, f"cannot open ROS bag ({relayed(err)}){hint}",
                             position=_open_position(p, ros1)) from err
    try:
        yield reader
    finally:
        with contextlib.suppress(Exception):
            reader.close()


def _open_position(p: Path, ros1: bool) -> str:
    """Where opening a bag reads first: what a failed open names as the position."""
    if ros1:
        return f"byte {len(ROS1_MAGIC)} (bag header record and the index it points to)"
    bag = _bag_path(p)
    if bag.is_dir():
        return "metadata.yaml and the storage files it lists (schema, index)"
    return "storage header (schema, index)"


def _topics(reader: AnyReader) -> str:
    seen = dict.fromkeys(f"{c.topic} ({c.msgtype})" for c in reader.connections)
    return ", ".join(seen) or "none"


def _pick(reader: AnyReader, msgtype: str, topic: str | None, path: str, error=EventFileError):
    """Connections of the chosen topic of ``msgtype`` (default: the first such topic)."""
    if topic is not None:
        chosen = [c for c in reader.connections if c.topic == topic]
        if not chosen:
            raise error(path, f"no topic {topic!r} in the bag (topics: {_topics(reader)})")
        wrong = {c.msgtype for c in chosen} - {msgtype}
        if wrong:
            raise error(path, f"topic {topic!r} has type {', '.join(sorted(wrong))}, expected "
                        f"{msgtype}")
        return chosen
    of_type = [c for c in reader.connections if c.msgtype == msgtype]
    if not of_type:
        return []
    return [c for c in of_type if c.topic == of_type[0].topic]


class RosbagSource(EventSource):
    """``dvs_msgs/EventArray`` messages of one topic, one message per raw chunk.

    Positions in errors are ``topic /t message #k (bag time n ns)``, k counted from 0 on that
    topic.
    """

    def __init__(self, path: str | os.PathLike, *, width: int | None = None,
                 height: int | None = None, sort: bool = False, drop_off_sensor: bool = False,
                 events_topic: str | None = None):
        path = os.fspath(path)
        with _open_bag(path) as reader:
            conns = _pick(reader, EVENT_ARRAY_TYPE, events_topic, path)
            if not conns:
                raise EventFileError(path, f"the bag has no {EVENT_ARRAY_TYPE} topic (topics: "
                                     f"{_topics(reader)})")
            self.topic = conns[0].topic
            self.ros_version = 2 if reader.is2 else 1
            self.fast = all(reader.typestore.fielddefs.get(name)
                            == _CANONICAL[self.ros_version].fielddefs[name]
                            for name in _CHECKED_TYPES)
            self.message_count = sum(c.msgcount for c in conns)
            self.declared_size = None
            if width is None or height is None:
                messages = self._decoded(reader, conns, path)
                head = next(messages, None)
                messages.close()
                if head is not None:
                    self.declared_size = head[1][1], head[1][2]
                if self.declared_size is None:
                    raise EventFileError(path, f"topic {self.topic!r} has no messages, so the "
                                         f"sensor size is unknown: give width and height",
                                         position=f"topic {self.topic} message #0")
                if min(self.declared_size) <= 0 or max(self.declared_size) > 65535:
                    raise EventFileError(path, f"the first message declares sensor size "
                                         f"{self.declared_size[0]}x{self.declared_size[1]}: give "
                                         f"width and height",
                                         position=f"topic {self.topic} message #0")
        super().__init__(path, width if width is not None else self.declared_size[0],
                         height if height is not None else self.declared_size[1], sort=sort,
                         drop_off_sensor=drop_off_sensor)
        self._current = (0, 0, 0, 0)

    def _decoded(self, reader: AnyReader, conns, path: str):
        """((bag time ns), ((t, x, y, p), width, height)) per message, errors wrapped."""
        k = -1
        try:
            for k, (conn, bag_ns, raw) in enumerate(reader.messages(connections=conns)):
                try:
                    if self.fast:
                        decode = decode_event_array_cdr if reader.is2 else decode_event_array_ros1
                        decoded = decode(raw)
                    else:
                        decoded = decode_event_array_generic(reader.deserialize(raw, conn.msgtype))
                except Exception as err:  # ValueError of ours, rosbags' errors, odd fields
                    raise EventFileError(path, f"malformed {EVENT_ARRAY_TYPE} message ({relayed(err)})",
                                         position=f"topic {self.topic} message #{k} (bag time "
                                         f"{bag_ns} ns)") from err
                yield bag_ns, decoded
        except PcaflowError:
            raise
        except Exception as err:
            raise EventFileError(path, f"cannot read the bag ({relayed(err)})",
                                 position=f"topic {self.topic} after message #{k}") from err

    def _raw_chunks(self) -> Iterator[EventArray]:
        first = 0
        with _open_bag(self.path) as reader:
            conns = _pick(reader, EVENT_ARRAY_TYPE, self.topic, self.path)
            messages = self._decoded(reader, conns, self.path)
            for k, (bag_ns, ((t, x, y, p), w, h)) in enumerate(messages):
                if self.declared_size is None and min(w, h) > 0:
                    self.declared_size = (w, h)
                if min(w, h) > 0 and (w, h) != self.declared_size:
                    first_w, first_h = self.declared_size
                    raise EventFileError(self.path, f"message declares sensor size {w}x{h}, the "
                                         f"first one {first_w}x{first_h}",
                                         position=f"topic {self.topic} message #{k} (bag time "
                                         f"{bag_ns} ns)")
                if len(t) and int(t.min()) < 0:
                    i = int(np.argmin(t))
                    raise EventFileError(self.path, f"event time {int(t[i])} us is negative "
                                         f"(event times must be >= 0)",
                                         position=f"topic {self.topic} message #{k} (bag time "
                                         f"{bag_ns} ns), event #{i} of that message")
                self._current = (first, k, len(t), bag_ns)
                first += len(t)
                yield EventArray(t, x, y, p, self.width, self.height)

    def position_of(self, event_index: int) -> str:
        first, k, n, bag_ns = self._current
        if first <= event_index < first + n:
            return (f"topic {self.topic} message #{k} (bag time {bag_ns} ns), event "
                    f"#{event_index - first} of that message")
        return f"event #{event_index}"

    def metadata(self) -> dict[str, Any]:
        return {"format": f"ROS {self.ros_version} bag", "events_topic": self.topic,
                "messages": self.message_count, "decoder": "numpy" if self.fast else "rosbags"}


def open_events(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                sort: bool = False, drop_off_sensor: bool = False,
                events_topic: str | None = None, imu_topic: str | None = None,
                pose_topic: str | None = None) -> RosbagSource:
    """Open the event topic of a ROS bag as a streaming source (``imu_topic`` / ``pose_topic``
    are accepted for symmetry with :func:`open_sequence` and ignored)."""
    return RosbagSource(path, width=width, height=height, sort=sort,
                        drop_off_sensor=drop_off_sensor, events_topic=events_topic)


def _read_side_topics(path: str, imu_topic: str | None, pose_topic: str | None) -> dict[str, Any]:
    """IMU samples and poses of the chosen topics, in one pass over the bag."""
    with _open_bag(path) as reader:
        imu_conns = _pick(reader, IMU_TYPE, imu_topic, path, TrajectoryError)
        pose_conns = _pick(reader, POSE_TYPE, pose_topic, path, TrajectoryError)
        imu_rows: list[tuple] = []
        pose_rows: list[tuple] = []
        frame_id = None
        counts = {"imu": -1, "pose": -1}
        wanted = {c.topic: "imu" for c in imu_conns} | {c.topic: "pose" for c in pose_conns}
        conn_topic = {"imu": imu_conns[0].topic if imu_conns else None,
                      "pose": pose_conns[0].topic if pose_conns else None}
        if wanted:
            kind = "imu"
            try:
                for conn, bag_ns, raw in reader.messages(connections=imu_conns + pose_conns):
                    kind = wanted[conn.topic]
                    counts[kind] += 1
                    m = reader.deserialize(raw, conn.msgtype)
                    if kind == "imu":
                        w, a = m.angular_velocity, m.linear_acceleration
                        imu_rows.append((stamp_us(m.header.stamp), w.x, w.y, w.z, a.x, a.y, a.z))
                    else:
                        q, pos = m.pose.orientation, m.pose.position
                        frame_id = m.header.frame_id if frame_id is None else frame_id
                        pose_rows.append((stamp_us(m.header.stamp), pos.x, pos.y, pos.z,
                                          q.x, q.y, q.z, q.w))
            except Exception as err:
                raise TrajectoryError(path, f"cannot read message ({relayed(err)})",
                                      position=f"topic {conn_topic[kind]} message "
                                      f"#{counts[kind]}") from err
    imu = None
    if imu_rows:
        a = np.asarray(imu_rows, dtype=np.float64)
        t = np.asarray([r[0] for r in imu_rows], np.int64)
        _check_times(path, t, conn_topic["imu"], strict=False)
        imu = ImuSamples(t, a[:, 1:4], a[:, 4:7],
                         info={"path": path, "format": f"ROS bag {IMU_TYPE}",
                               "topic": conn_topic["imu"]})
        imu.check(positions=lambda k: f"topic {conn_topic['imu']} message #{k}")
    traj = None
    if pose_rows:
        a = np.asarray(pose_rows, dtype=np.float64)
        t = np.asarray([r[0] for r in pose_rows], np.int64)
        _check_times(path, t, conn_topic["pose"], strict=True)
        far = np.flatnonzero(~np.all(np.abs(a[:, 1:4]) <= POSITION_LIMIT_M, axis=1))
        if far.size:
            raise TrajectoryError(path, f"position {a[far[0], 1:4].tolist()} m is not finite or "
                                  f"beyond +-{POSITION_LIMIT_M:g} m per axis",
                                  position=f"topic {conn_topic['pose']} message #{far[0]}")
        with np.errstate(over="ignore", invalid="ignore"):  # huge components: an error below
            norm = np.linalg.norm(a[:, 4:8], axis=1)
        bad = np.flatnonzero(~(np.abs(norm - 1.0) <= 1e-6))  # Trajectory.check's tolerance
        if bad.size:
            raise TrajectoryError(path, f"orientation quaternion has norm {norm[bad[0]]:.6g}, "
                                  f"expected a unit quaternion",
                                  position=f"topic {conn_topic['pose']} message #{bad[0]}")
        traj = Trajectory(t, a[:, 1:4], a[:, 4:8],
                          info={"path": path, "format": f"ROS bag {POSE_TYPE}",
                                "topic": conn_topic["pose"], "frame_id": frame_id})
        traj.check()  # finite values
    return {"imu": imu, "groundtruth": traj, "imu_topic": conn_topic["imu"],
            "pose_topic": conn_topic["pose"], "groundtruth_frame_id": frame_id}


def _check_times(path: str, t: np.ndarray, topic: str, strict: bool) -> None:
    bad = np.flatnonzero(t[1:] <= t[:-1] if strict else t[1:] < t[:-1])
    if bad.size:
        k = int(bad[0]) + 1
        need = "increase" if strict else "not decrease"
        raise TrajectoryError(path, f"header stamp {t[k]} us after {t[k - 1]} us (stamps must "
                              f"{need})", position=f"topic {topic} message #{k}")


def open_sequence(path: str | os.PathLike, *, width: int | None = None, height: int | None = None,
                  sort: bool = False, drop_off_sensor: bool = False,
                  events_topic: str | None = None, imu_topic: str | None = None,
                  pose_topic: str | None = None) -> Sequence:
    """Events plus IMU (``sensor_msgs/Imu``) and motion-capture poses (``PoseStamped``).

    ``extra``: ``events_topic``, ``imu_topic``, ``pose_topic`` (None where absent),
    ``groundtruth_frame_id`` (the poses' ``header.frame_id``), ``ros_version``.
    """
    events = open_events(path, width=width, height=height, sort=sort,
                         drop_off_sensor=drop_off_sensor, events_topic=events_topic)
    side = _read_side_topics(events.path, imu_topic, pose_topic)
    return Sequence(path=events.path, events=events, imu=side["imu"],
                    groundtruth=side["groundtruth"],
                    extra={"events_topic": events.topic, "imu_topic": side["imu_topic"],
                           "pose_topic": side["pose_topic"],
                           "groundtruth_frame_id": side["groundtruth_frame_id"],
                           "ros_version": events.ros_version})
