"""Streaming a sequence through a flow method: chunks of events in, chunks of flow out."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from pcaflow.datasets.events import DEFAULT_CHUNK_EVENTS, EventArray, EventSource
from pcaflow.flow.estimator import make_estimator, with_normalized_flow
from pcaflow.flow.result import FlowResult


def default_options(method: str) -> dict:
    """The option dataclasses of ``method`` with their defaults, by component name."""
    return make_estimator(method, 16, 16).options()


def flow_columns(events: EventArray, result: FlowResult, camera=None) -> dict[str, np.ndarray]:
    """Per-event output columns of a chunk: ``vx``, ``vy`` (px/s), ``lifetime_s``, ``valid``,
    ``reason``; with a calibration ``vx_n``, ``vy_n``: the flow in normalized camera coordinates
    (1/s), through the per-pixel Jacobian d(normalized)/d(pixel); for the PCA methods
    ``t_ref_us``: the time the flow describes (centroid of its support, int64 µs); for ``pca``
    ``planarity``: the ``l_min / l_mid`` its planarity test saw (NaN where no fit reached it)."""
    if camera is not None:
        result = with_normalized_flow(result, events, camera)
    cols = {"vx": result.vx, "vy": result.vy, "lifetime_s": result.lifetime_s,
            "valid": result.valid, "reason": result.reason}
    if camera is not None:
        cols["vx_n"], cols["vy_n"] = result.vx_n, result.vy_n
    if result.t_ref_us is not None:
        cols["t_ref_us"] = result.t_ref_us
    if result.planarity is not None:
        cols["planarity"] = result.planarity
    return cols


def iter_flow(source: EventSource, method: str = "pca", *, options: dict | None = None,
              camera=None, chunk_events: int = DEFAULT_CHUNK_EVENTS,
              progress: Callable[[int], None] | None = None
              ) -> Iterator[tuple[EventArray, dict[str, np.ndarray]]]:
    """Yield ``(events, columns)`` chunk by chunk (see :func:`flow_columns`), in stream order.

    ``options``: component name -> options dataclass (defaults from :func:`default_options`).
    One estimator carries its state across chunks, so the output does not depend on
    ``chunk_events``. ``progress(events_done)`` is called after each chunk.
    """
    est = make_estimator(method, source.width, source.height, **(options or {}))
    done = 0
    for chunk in source.chunks(chunk_events):
        yield chunk, flow_columns(chunk, est.process(chunk), camera)
        done += len(chunk)
        if progress is not None:
            progress(done)
