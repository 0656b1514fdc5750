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


def test_normalized_flow_kernel_matches_the_array_reference():
    """``with_normalized_flow`` (one compiled pass) against the plain numpy arithmetic of
    ``normalized_normal_flow`` on the looked-up Jacobians: equal to rounding on the valid rows,
    NaN on the others; an event off the table is an error naming it."""
    from pcaflow.calib import CameraModel
    from pcaflow.datasets.events import EventArray
    from pcaflow.flow.estimator import normalized_normal_flow
    cam = CameraModel(64, 48, 50.0, 52.0, 31.0, 24.5, distortion="radtan",
                      dist_coeffs=(-0.37, 0.15, 0.001, -0.002, 0.0))
    rng = np.random.default_rng(4)
    n = 5000
    x = rng.integers(0, 64, n).astype(np.uint16)
    y = rng.integers(0, 48, n).astype(np.uint16)
    ev = EventArray(np.arange(n, dtype=np.int64), x, y, np.ones(n, np.int8), 64, 48)
    valid = rng.random(n) < 0.4
    vx = np.where(valid, rng.normal(0, 300, n), np.nan)
    vy = np.where(valid, rng.normal(0, 300, n), np.nan)
    vx[np.flatnonzero(valid)[:3]] = 0.0          # a zero flow: 0 / 0 gives NaN in both
    vy[np.flatnonzero(valid)[:3]] = 0.0
    fake = FlowResult(vx, vy, np.ones(n), valid,
                      np.where(valid, Reason.OK, Reason.DEGENERATE).astype(np.uint8))
    got = with_normalized_flow(fake, ev, cam)
    ok = np.flatnonzero(valid)
    want_x, want_y = normalized_normal_flow(vx[ok], vy[ok], cam.flow_jacobian_lut()[y[ok], x[ok]])
    np.testing.assert_allclose(got.vx_n[ok], want_x, rtol=1e-13, atol=0, equal_nan=True)
    np.testing.assert_allclose(got.vy_n[ok], want_y, rtol=1e-13, atol=0, equal_nan=True)
    assert np.isnan(got.vx_n[~valid]).all() and np.isnan(got.vy_n[~valid]).all()
    assert np.isnan(got.vx_n[ok[:3]]).all()
    off = EventArray(ev.t, np.where(np.arange(n) == ok[7], 64, x).astype(np.uint16), y, ev.p, 65, 48)
    with pytest.raises(ValueError, match=f"off the 64x48 sensor at index {ok[7]}: x=64"):
        with_normalized_flow(fake, off, cam)
