"""The one module that talks to rerun: recordings of events, flow, lifetimes and trajectories.

Everything here writes a ``.rrd`` file that opens in the rerun viewer (``rerun FILE.rrd``).
Time is logged on the timeline ``time`` as the recording's own timestamps (seconds since the
time base of the recording, not shifted to zero).
"""

from __future__ import annotations

import colorsys
import contextlib
from pathlib import Path

import numpy as np

from pcaflow.atomic import atomic_path
from pcaflow.datasets.events import EventArray


def direction_colors(vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
    """RGB uint8 (N, 3) colours encoding flow direction as hue (the usual flow colour wheel)."""
    ang = (np.arctan2(vy, vx) + np.pi) / (2 * np.pi)
    hsv = np.stack([ang, np.ones_like(ang), np.ones_like(ang)], axis=1)
    rgb = np.array([colorsys.hsv_to_rgb(*h) for h in hsv]) if len(hsv) else np.zeros((0, 3))
    return (rgb * 255).astype(np.uint8)


def lifetime_colors(lifetime_s: np.ndarray, max_s: float = 0.03) -> np.ndarray:
    """RGB uint8 (N, 3): short lifetimes (fast edges) yellow, long ones dark blue."""
    f = np.clip(np.nan_to_num(lifetime_s, nan=max_s) / max_s, 0.0, 1.0)
    return (np.stack([1 - f, 1 - 0.6 * f, 0.2 + 0.5 * f], axis=1) * 255).astype(np.uint8)


class _Recording:
    """A ``.rrd`` file written under a temporary name and renamed by :meth:`close`, so that a
    failed run leaves no partial recording under the final name. A context manager."""

    def __init__(self, path, application_id: str):
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        # the temporary of pcaflow.atomic: a unique name per run, removed on every exit path
        # Python sees, and found and removed by the next run if this one is killed
        self._stack = contextlib.ExitStack()
        self._tmp = self._stack.enter_context(atomic_path(self.path))
        self.rec = rr.RecordingStream(application_id)
        self.rec.save(str(self._tmp))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
        self._stack.close()               # renames the temporary onto the path

    def abort(self) -> None:
        """Drop the recording (after an error): nothing is left under its name."""
        self.rec.disconnect()
        err = RuntimeError("recording aborted")
        self._stack.__exit__(type(err), err, None)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


class FlowRecording(_Recording):
    """A rerun recording of events and per-event flow, logged window by window.

    ``window_us``: events of each window are logged together at the window's end time;
    ``max_arrows``: flow arrows per window (a deterministic subsample of the valid events);
    ``arrow_scale_s``: arrow length = flow (px/s) x this (s).
    """

    def __init__(self, path, application_id: str = "pcaflow", window_us: int = 10_000,
                 max_arrows: int = 400, arrow_scale_s: float = 0.01):
        super().__init__(path, application_id)
        self.window_us = int(window_us)
        self.max_arrows = int(max_arrows)
        self.arrow_scale_s = float(arrow_scale_s)

    def log_window(self, events: EventArray, vx, vy, lifetime_s, valid) -> None:
        """Log one window of events and their flow at the time of its last event."""
        rr = self._rr
        if len(events) == 0:
            return
        self.rec.set_time("time", duration=float(events.t[-1]) * 1e-6)
        xy = np.stack([events.x, events.y], axis=1).astype(np.float32) + 0.5
        pol = np.where(events.p[:, None] > 0, np.array([[230, 60, 60]]), np.array([[60, 90, 230]]))
        self.rec.log("events", rr.Points2D(xy, colors=pol.astype(np.uint8), radii=0.5))
        ok = np.flatnonzero(np.asarray(valid, bool))
        if ok.size:
            step = max(1, ok.size // self.max_arrows)
            sel = ok[::step][: self.max_arrows]
            vec = np.stack([vx[sel], vy[sel]], axis=1) * self.arrow_scale_s
            self.rec.log("flow", rr.Arrows2D(origins=xy[sel], vectors=vec.astype(np.float32),
                                             colors=direction_colors(vx[sel], vy[sel])))
            self.rec.log("lifetime", rr.Points2D(xy[ok], colors=lifetime_colors(lifetime_s[ok]),
                                                 radii=0.5))

    def log_chunk(self, chunk) -> None:
        """Log a :class:`pcaflow.flow.chunk.FlowChunk`, cut into windows of ``window_us``."""
        f = chunk.flow
        self.log_all(chunk.events, f.vx, f.vy, f.lifetime_s, f.valid)

    def log_all(self, events: EventArray, vx, vy, lifetime_s, valid) -> None:
        """Log a whole stream, cut into windows of ``window_us``."""
        if len(events) == 0:
            return
        edges = np.arange(events.t[0], events.t[-1] + self.window_us, self.window_us)
        cuts = np.searchsorted(events.t, edges[1:], side="left")
        start = 0
        for c in cuts:
            if c > start:
                s = slice(start, int(c))
                self.log_window(events[s], vx[s], vy[s], lifetime_s[s], valid[s])
            start = int(c)
        if start < len(events):
            s = slice(start, len(events))
            self.log_window(events[s], vx[s], vy[s], lifetime_s[s], valid[s])


def read_entities(path) -> dict[str, int]:
    """Entity path -> number of logged rows in a ``.rrd`` file (for checking recordings)."""
    from rerun.chunk import RrdReader

    counts: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


class VoRecording(_Recording):
    """A rerun recording of a VO run: camera trajectory and frustum over time, ground truth,
    lifetime-sharpened event images at the keyframes, and flow arrows.

    Use as a context manager (written under a temporary name, renamed on success).
    """

    def __init__(self, path, camera, application_id: str = "pcaflow-vo", max_arrows: int = 300):
        super().__init__(path, application_id)
        self.camera = camera
        self.max_arrows = max_arrows

    def log_image(self, t_us: int, image: np.ndarray, name: str = "world/camera/events") -> None:
        rr = self._rr
        self.rec.set_time("time", duration=t_us * 1e-6)
        img = np.clip(image / max(float(np.percentile(image, 99.5)), 1e-9), 0, 1)
        self.rec.log(name, rr.Image((img * 255).astype(np.uint8)))

    def log_flow(self, t_us: int, x, y, vx, vy) -> None:
        rr = self._rr
        n = len(x)
        if n == 0:
            return
        sel = np.linspace(0, n - 1, min(n, self.max_arrows)).astype(np.int64)
        self.rec.set_time("time", duration=t_us * 1e-6)
        vec = np.stack([vx[sel], vy[sel]], axis=1) * 0.02
        self.rec.log("world/camera/flow", rr.Arrows2D(
            origins=np.stack([x[sel], y[sel]], axis=1).astype(np.float32) + 0.5,
            vectors=vec.astype(np.float32), colors=direction_colors(vx[sel], vy[sel])))

    def log_trajectories(self, est, gt=None) -> None:
        """Static paths, and the camera pose (with its frustum) at every estimated keyframe."""
        rr = self._rr
        self.rec.log("world/estimate/path", rr.LineStrips3D([est.p_w_b], colors=[[230, 60, 60]]), static=True)
        if gt is not None and len(gt):
            self.rec.log("world/groundtruth/path", rr.LineStrips3D([gt.p_w_b], colors=[[40, 40, 40]]), static=True)
        cam = self.camera
        self.rec.log("world/camera", rr.Pinhole(focal_length=[cam.fx, cam.fy], principal_point=[cam.cx, cam.cy],
                                          width=cam.width, height=cam.height, image_plane_distance=0.1),
                     static=True)
        T = est.as_matrices()
        for k in range(len(est)):
            self.rec.set_time("time", duration=est.t_us[k] * 1e-6)
            self.rec.log("world/camera", rr.Transform3D(translation=T[k, :3, 3], mat3x3=T[k, :3, :3]))
