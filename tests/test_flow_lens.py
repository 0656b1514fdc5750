"""Normal flow through a lens, against the simulator's independently computed ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from pcaflow.datasets import open_sequence
from pcaflow.flow.estimator import with_normalized_flow
from pcaflow.flow.result import FlowResult, Reason


@pytest.fixture(scope="module")
def lens_sequence(tmp_path_factory):
    from pcaflow.datasets.sim.simulator import read_groundtruth_flow, run_simulation
    d = tmp_path_factory.mktemp("lens") / "seq"
    run_simulation(d, preset="davis240c", motion="6dof", duration_s=0.15, seed=3)
    return open_sequence(d), read_groundtruth_flow(d)

def test_pixel_normal_flow_maps_to_the_normalized_normal_flow(lens_sequence):
    """The simulator gives each event's normal flow both in distorted pixels and in normalized
    coordinates (the motion field of the undistorted ray, projected on the normal of the
    undistorted edge). Mapping the pixel one as a normal-flow constraint reproduces the
    normalized one to rounding; mapping it as a vector (J v) is 9 % off (median) through the
    ECD lens."""
    seq, gt = lens_sequence
    ev = seq.events.read()
    px = gt["normal_flow_px_s"]
    # signal events with a normal flow (a pixel inside a uniform patch has none)
    signal = (gt["source"] == 0) & (np.linalg.norm(px, axis=1) > 0)
    n = len(ev)
    fake = FlowResult(px[:, 0].copy(), px[:, 1].copy(), np.ones(n), signal,
                      np.where(signal, Reason.OK, Reason.DEGENERATE).astype(np.uint8))
    m = with_normalized_flow(fake, ev, seq.camera)
    want = gt["normal_flow_normalized_s"][signal]
    got = np.stack([m.vx_n, m.vy_n], 1)[signal]
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    jv = np.einsum("nij,nj->ni", seq.camera.flow_jacobian_events(ev.x, ev.y), px)[signal]
    rel = np.linalg.norm(jv - want, axis=1) / np.linalg.norm(want, axis=1)
    assert np.median(rel) > 0.03
