"""The one record of per-event flow that every consumer reads: a chunk of events and its flow."""

from __future__ import annotations

import dataclasses

import numpy as np

from pcaflow.datasets.events import EventArray
from pcaflow.flow.result import FlowResult


@dataclasses.dataclass(frozen=True, eq=False)
class FlowChunk:
    """A chunk of ``events`` (one :class:`EventArray`, stream order) and its ``flow``
    (:class:`FlowResult`, one row per event: pixel normal flow px/s, lifetime s, valid, reason;
    with a calibration the normal flow in normalized coordinates, 1/s; for the PCA methods the
    reference time ``t_ref_us``; for ``pca`` the ``planarity`` of each estimate), from the
    flow ``method``. :func:`pcaflow.flow.run.run_flow` yields these; the flow writer, rerun,
    the metrics and the VO read them."""

    events: EventArray
    flow: FlowResult
    method: str

    def __post_init__(self):
        if len(self.flow) != len(self.events):
            raise ValueError(f"flow has {len(self.flow)} rows, the chunk {len(self.events)} events")

    def __len__(self) -> int:
        return len(self.events)

    def columns(self) -> dict[str, np.ndarray]:
        """The per-event columns of the flow file (``datasets.formats.flow_file``), without the events'
        own: ``vx``, ``vy``, ``lifetime_s``, ``valid``, ``reason``, and where present ``vx_n``,
        ``vy_n``, ``t_ref_us``, ``planarity``."""
        f = self.flow
        cols = {"vx": f.vx, "vy": f.vy, "lifetime_s": f.lifetime_s, "valid": f.valid,
                "reason": f.reason}
        for name in ("vx_n", "vy_n", "t_ref_us", "planarity"):
            if getattr(f, name) is not None:
                cols[name] = getattr(f, name)
        return cols
