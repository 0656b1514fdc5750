"""Streaming a sequence through a flow method: chunks of events in, :class:`FlowChunk` out.

``default_options`` (the option dataclasses of a method, by component name) is the estimator
registry's, re-exported here for the callers of :func:`run_flow`."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence

import numpy as np

from pcaflow.datasets.events import DEFAULT_CHUNK_EVENTS, EventArray, EventSource
from pcaflow.errors import ConfigError
from pcaflow.flow.chunk import FlowChunk
from pcaflow.flow.estimator import default_options, make_estimator, with_normalized_flow

__all__ = ["default_options", "estimate_flow", "run_flow"]
from pcaflow.flow.result import FlowResult


def run_flow(source: EventSource | EventArray, method: str = "pca", *,
             options: dict | None = None, camera=None,
             chunk_events: int = DEFAULT_CHUNK_EVENTS,
             progress: Callable[[int], None] | None = None,
             state_at: Sequence[int] = (),
             on_state: Callable[[int, object], None] | None = None) -> Iterator[FlowChunk]:
    """Flow of a stream, one :class:`FlowChunk` per chunk of ``chunk_events`` events, in stream
    order: the one entry point behind ``pcaflow flow``, :func:`estimate_flow` and the VO.

    ``options``: component name -> options dataclass (defaults from :func:`default_options`).
    ``camera``: a calibration (:class:`pcaflow.calib.CameraModel`); with it each chunk's flow
    also holds ``vx_n``, ``vy_n``, the normal flow in normalized coordinates (1/s). One
    estimator carries its state across chunks, so the output does not depend on
    ``chunk_events``. ``progress(events_done)`` is called after each chunk.
    ``state_at`` (µs) with ``on_state(t, estimator)``: called once per time ``t``, in order,
    when the events before ``t`` are processed and none at or after it (a chunk that spans
    ``t`` is processed and yielded in two parts; times beyond the stream get the final state),
    e.g. for :func:`pcaflow.flow.state.state_digest`.
    """
    if chunk_events <= 0:
        raise ConfigError(f"chunk size must be positive, got {chunk_events}")
    if isinstance(source, EventArray):
        chunks = (source[i:i + chunk_events] for i in range(0, len(source), chunk_events))
    elif isinstance(source, EventSource):
        chunks = source.chunks(chunk_events)
    else:
        raise ConfigError(f"expected an EventSource or EventArray, got {type(source).__name__}")
    check_camera(camera, source.width, source.height)
    est = make_estimator(method, source.width, source.height, **(options or {}))
    marks = sorted(int(t) for t in state_at) if on_state is not None else []
    done = 0
    for chunk in chunks:
        n = len(chunk)
        while marks and len(chunk):
            cut = int(np.searchsorted(chunk.t, marks[0], "left"))
            if cut == len(chunk):
                break
            if cut:
                yield _flow_chunk(est, chunk[:cut], camera, method)
                chunk = chunk[cut:]
            on_state(marks.pop(0), est)
        if len(chunk) or not n:
            yield _flow_chunk(est, chunk, camera, method)
        done += n
        if progress is not None:
            progress(done)
    for t in marks:
        on_state(t, est)


def check_camera(camera, width: int, height: int) -> None:
    """ConfigError unless ``camera`` (None: no calibration, nothing to check) is for a
    ``width`` x ``height`` sensor."""
    if camera is not None and (camera.width, camera.height) != (width, height):
        raise ConfigError(f"calibration is for a {camera.width}x{camera.height} sensor, the "
                          f"events are from a {width}x{height} sensor")


def _flow_chunk(est, chunk: EventArray, camera, method: str) -> FlowChunk:
    flow = est.process(chunk)
    if camera is not None:
        flow = with_normalized_flow(flow, chunk, camera)
    return FlowChunk(chunk, flow, method)


def estimate_flow(source: EventSource | EventArray, method: str = "pca",
                  chunk_events: int = DEFAULT_CHUNK_EVENTS,
                  progress: Callable[[int], None] | None = None, camera=None,
                  **options) -> FlowResult:
    """Flow of a whole stream in memory: :func:`run_flow`'s chunks joined into one
    :class:`FlowResult` (one row per event, stream order). ``options``: components by name
    (``pca=PcaFlowOptions(...)``)."""
    parts = [c.flow for c in run_flow(source, method, options=options, camera=camera,
                                      chunk_events=chunk_events, progress=progress)]
    if not parts:
        width, height = source.width, source.height
        flow = make_estimator(method, width, height, **options).process(EventArray.empty(width, height))
        if camera is not None:
            flow = with_normalized_flow(flow, EventArray.empty(width, height), camera)
        parts = [flow]
    return FlowResult.concatenate(parts)
