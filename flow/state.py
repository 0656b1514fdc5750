"""What of a flow estimator's streaming state can still change the flow of later events.

Two runs of one estimator give the same flow for every event from ``t`` on exactly when their
states agree at ``t`` on what a later event can read: :func:`state_digest` reduces a state to
that and hashes it. Time shards (of the flow in :mod:`pcaflow.batch_jobs`, of the VO in
:mod:`pcaflow.vo.shards`) compare a shard's digest after its warm-up with the previous
shard's at the same time.
"""

from __future__ import annotations

import hashlib

import numpy as np

from pcaflow.flow.filters import NEVER
from pcaflow.flow.pca import W_HEAD

#: Flow methods whose streaming state :func:`state_digest` knows (others are never sharded).
SHARDABLE_METHODS = ("pca", "pca-weighted", "pca-levels")


def state_digest(est, t_us: int) -> str:
    """SHA-256 of the part of a PCA estimator's state that can change the flow of an event at
    or after ``t_us``. Every kernel reads a stored time only through ``t - stored <= horizon``
    (or ``<``), so a time older than the longest horizon that reads it is replaced by "never"
    first: the filter's ``last_t`` (refractory periods, the longest activity support), the
    surface (the oldest age a fit may read, ``pca.surface_refresh_us``), the accepted-event
    times ``fire``
    (``surface_refresh_us``), the weighted flow buffer (``weighted.max_age_us``; its flows
    and reference times count only where its time does). The event-rate estimate and its
    clock are hashed bit for bit when the activity filter is on. The planarity window's ring
    is hashed oldest first, without the position of its next slot (which counts every fit
    since the stream's start). Any other state array is
    hashed whole: an unknown array can only make a seam look different (a recomputation),
    never equal when it is not."""
    f = est.filter
    ref, act, pca = f.refractory, f.activity, est.pca
    h_filter = max((ref.same_polarity_us, ref.opposite_polarity_us) if ref.enabled else (0,))
    if act.enabled:
        h_filter = max(h_filter, act.longest_support_us())
    horizons = {"filter.last_t": h_filter,
                "surface": max(pca.longest_age_us(), pca.surface_refresh_us),
                "fire": pca.surface_refresh_us}
    weighted = {"flow_t", "flow_tref", "flow_vx", "flow_vy"}
    skip = {"filter.rate", "filter.clock"}
    sha = hashlib.sha256()
    arrays = [(f"{prefix}{name}", v) for obj, prefix in ((est, ""), (f, "filter."))
              for name, v in sorted(vars(obj).items()) if isinstance(v, np.ndarray)]
    for name, a in arrays:
        if name in skip or (name in weighted and hasattr(est, "weighted")):
            continue
        if name in horizons:
            a = np.where(t_us - a > horizons[name] + 1, NEVER, a)
        elif name in ("planarity_ring", "planarity_meta"):
            a = _planarity_canonical(name, a, est.planarity_meta)
        sha.update(name.encode() + np.ascontiguousarray(a).tobytes())
    if act.enabled:
        sha.update(f.rate.tobytes() + f.clock.tobytes())
    if hasattr(est, "weighted") and hasattr(est, "flow_t"):
        live = ~(t_us - est.flow_t > est.weighted.max_age_us + 1)
        for name in sorted(weighted):
            sha.update(name.encode() + np.ascontiguousarray(np.where(live, getattr(est, name),
                                                                     0)).tobytes())
    return sha.hexdigest()


def _planarity_canonical(name: str, a: np.ndarray, meta: np.ndarray) -> np.ndarray:
    """The planarity window (``pcaflow.flow.pca.planarity_window``) without where its ring
    starts: each level's ring rolled to oldest first, the next-slot column zeroed."""
    if name == "planarity_ring":
        return np.stack([np.roll(row, -int(head)) for row, head in zip(a, meta[:, W_HEAD])])
    out = a.copy()
    out[:, W_HEAD] = 0
    return out
