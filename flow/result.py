"""The per-event result every flow method returns."""

from __future__ import annotations

import dataclasses
import enum

import numpy as np


class Reason(enum.IntEnum):
    """Why an event has (or has no) flow estimate. Stored as uint8 per event."""

    OK = 0
    FILTERED_REFRACTORY = 1       #: dropped by the refractory filter (paper §4.1)
    FILTERED_ACTIVITY = 2         #: dropped by the adaptive activity filter (eqs. 3-4)
    TOO_FEW_NEIGHBOURS = 3        #: not enough active events in the neighbourhood
    PLANE_REJECTED = 4            #: consensus check failed (eqs. 7-9) / fit did not converge
    DEGENERATE = 5                #: plane parallel to time axis, zero or infinite speed, ill-conditioned
    NO_REGULARIZATION_SUPPORT = 6 #: weighted variant: no active flow in the neighbourhood


@dataclasses.dataclass(frozen=True, eq=False)
class FlowResult:
    """Per-event flow, one row per input event, in input order.

    ``vx``, ``vy``: float64 pixel-space normal flow, px/s (NaN where not valid);
    ``lifetime_s``: float64, time the edge needs to move one pixel, s (NaN where not valid);
    ``valid``: bool; ``reason``: uint8 :class:`Reason` code.
    ``vx_n``, ``vy_n``: optional float64 flow in normalized camera coordinates, 1/s (NaN where
    not valid); ``None`` when no calibration was given.
    ``t_ref_us``: optional int64 reference time of the flow, µs, same time base as the events:
    the time the fitted plane's flow describes, i.e. the mean timestamp of the neighbourhood
    events of the (final) fit (the centroid ``mu_t`` of eqs. (6)-(7)), rounded to the nearest
    µs; for events without flow, the event's own time. Set by the PCA estimators (see
    ``docs/algorithms.md`` for the per-method definition); ``None`` for the baselines.
    ``planarity``: optional float64 ``l_min / l_mid`` of the scaled scatter matrix that the
    planarity test of :class:`~pcaflow.flow.options.PcaFlowOptions` saw (NaN where no fit reached
    that test); set by ``pca``, ``None`` for the other methods. A consumer can apply its own
    planarity threshold to estimates computed with the test off (``max_eigen_ratio = 1``).
    """

    vx: np.ndarray
    vy: np.ndarray
    lifetime_s: np.ndarray
    valid: np.ndarray
    reason: np.ndarray
    vx_n: np.ndarray | None = None
    vy_n: np.ndarray | None = None
    t_ref_us: np.ndarray | None = None
    planarity: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.vx)

    @classmethod
    def concatenate(cls, parts: list["FlowResult"]) -> "FlowResult":
        """Rows of ``parts`` in order; optional fields are kept only if every part has them."""
        if not parts:
            raise ValueError("concatenate of no FlowResult parts")
        out = {}
        for f in dataclasses.fields(cls):
            columns = [getattr(q, f.name) for q in parts]
            out[f.name] = (None if any(c is None for c in columns) else np.concatenate(columns))
        return cls(**out)
