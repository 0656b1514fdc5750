"""VO on time shards joined into one trajectory (pcaflow.vo.shards) against the single run on
a real simulated sequence: the keyframe grid is the single run's, every window is present
once, each window's events are the single run's, and the joined trajectory is within the
measured tolerance of the single run's."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pcaflow import batch_jobs as bj
from pcaflow.datasets import open_sequence
from pcaflow.datasets.sim.simulator import run_simulation
from pcaflow.errors import ConfigError, TrajectoryError
from pcaflow.vo.pipeline import default_vo_options, run_vo
from pcaflow.vo.shards import (join_vo_shards, plan_vo_shards, run_vo_shard, run_vo_sharded)
from pcaflow.vo.trajectory_metrics import evaluate_trajectory

#: 3 s at 20 ms windows: 149 windows, cut into 3 shards of 50 (50 windows of tracker warm-up)
SHARD_US = 1_000_000
#: flow warm-up: 400 ms made the 4 s runs' joins equal to those with a warm-up from the start
WARMUP_US = 400_000


#: VO runs of a simulated sequence, single and sharded: not in the fast lane (pytest -m "not slow")
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("vo_shards") / "sim"
    run_simulation(out, scene="checkerboard", motion="6dof", duration_s=3.0, seed=0)
    return out


@pytest.fixture(scope="module")
def runs(sim):
    single = run_vo(open_sequence(sim))
    _, last, _ = bj.time_range(str(sim))
    with pytest.warns(UserWarning, match=r"VO shard 2: its flow state after the 400000 us "
                                         r"warm-up differs from shard 1's"):
        joined, join, plan = run_vo_sharded(lambda: open_sequence(sim), None, SHARD_US,
                                            warmup_us=WARMUP_US, last_us=last)
    return single, joined, join, plan


def _percent_deg(est, ref):
    e = evaluate_trajectory(est, ref)        # Sim(3): monocular
    return 100 * e.ate_trans.rmse / e.path_length_m, e.ate_rot.rmse


def test_grid_and_windows_are_the_single_runs(runs):
    single, joined, join, plan = runs
    assert len(plan.shards) == 3 and join.shards == 3
    np.testing.assert_array_equal(joined.keyframes_us, single.keyframes_us)
    assert [r.k for r in joined.windows] == list(range(len(single.windows)))
    for r, s in zip(joined.windows, single.windows):
        assert (r.t_start_us, r.t_end_us) == (s.t_start_us, s.t_end_us)
        # the warm-up gives each shard the single run's valid-flow events
        assert r.n_flow_events == s.n_flow_events, r.k
    # one k -> k+1 measurement per keyframe pair, none twice
    steps = [(m.i, m.j) for m in joined.measurements if m.j == m.i + 1]
    assert sorted(steps) == [(i, i + 1) for i in range(len(joined.keyframes_us) - 1)]
    assert len(set((m.i, m.j) for m in joined.measurements)) == len(joined.measurements)
    # both seams found their scale on most of the 15 windows around them
    assert all(n >= 8 for n in join.pairs), join.pairs
    # the flow state at each seam: shard 1's overlap reaches the recording's start (exact by
    # construction); shard 2's 400 ms of flow warm-up is shorter than the flow's memory (1 s
    # at slow edges, so 4 s by default), and its digest says so, although every window has
    # the single run's count of valid-flow events
    assert join.flow_exact == (True, False)


#: Position (RMSE after Sim(3), % of the path) and rotation (RMSE after Sim(3), deg) of the
#: joined trajectory against the single run's. Measured with the defaults (50 windows of
#: tracker warm-up): here 0.002 % / 0.025 deg fused, 0.002 % / 0.005 deg visual; on the 4 s
#: sequences of docs/batch.md at most 0.003 % / 0.016 deg fused, 0.002 % / 0.007 deg visual.
#: The bounds are 4-7 times those and below what an unsettled warm-up gives (30 windows:
#: 0.14 % / 0.31 deg fused, 0.35 % / 0.54 deg visual; 10 windows: up to 1.0 deg visual).
TOL_PERCENT, TOL_DEG = 0.02, 0.1
TOL_VISUAL_PERCENT, TOL_VISUAL_DEG = 0.02, 0.05


def test_joined_trajectory_is_close_to_the_single_run(runs, sim):
    """Within the measured tolerance of the single run; no worse against the ground truth."""
    single, joined, _, _ = runs
    pct, deg = _percent_deg(joined.trajectory, single.trajectory)
    vpct, vdeg = _percent_deg(joined.visual.as_trajectory(), single.visual.as_trajectory())
    msg = f"fused {pct:.3f} % / {deg:.3f} deg, visual {vpct:.3f} % / {vdeg:.3f} deg"
    assert pct < TOL_PERCENT and deg < TOL_DEG, msg
    assert vpct < TOL_VISUAL_PERCENT and vdeg < TOL_VISUAL_DEG, msg
    gt = open_sequence(sim).groundtruth
    (p1, d1), (p2, d2) = _percent_deg(single.trajectory, gt), _percent_deg(joined.trajectory, gt)
    assert p2 < p1 + TOL_PERCENT and d2 < d1 + TOL_DEG, (p1, d1, p2, d2)


def test_the_join_checks_a_general_choice_as_the_single_run_does(sim):
    """``scene_model_ratio`` 1 makes the probe take the general model on the plane, and
    ``max_chi2_ratio`` 1 makes its windows disagree beyond what the check accepts (the general
    solver's chi-square ratio is above the planar solver's on the simulator's planes), so the
    join, like run_vo, keeps a planar pass over the recording: the planar solver's run, bit
    for bit, and says so. One shard: the general pass runs once."""
    cfg = default_vo_options()
    cfg["vo"] = dataclasses.replace(cfg["vo"], scene_model_ratio=1.0, max_chi2_ratio=1.0,
                                    use_imu=False)
    _, last, _ = bj.time_range(str(sim))
    joined, _, plan = run_vo_sharded(lambda: open_sequence(sim), cfg, 10_000_000,
                                     warmup_us=WARMUP_US, last_us=last)
    assert plan.solver == "general" and joined.solver == "planar"
    assert "general model's windows disagree" in joined.scene_check
    assert joined.options["vo"].solver == "auto"
    forced = dict(cfg)
    forced["vo"] = dataclasses.replace(cfg["vo"], solver="planar")
    planar = run_vo(open_sequence(sim), forced)
    np.testing.assert_array_equal(joined.visual.T_w_c, planar.visual.T_w_c)


def test_one_shard_is_the_single_run(sim):
    single = run_vo(open_sequence(sim))
    _, last, _ = bj.time_range(str(sim))
    joined, join, plan = run_vo_sharded(lambda: open_sequence(sim), None, 10_000_000,
                                        warmup_us=WARMUP_US, last_us=last)
    assert len(plan.shards) == 1 and join.scales == (1.0,)
    np.testing.assert_array_equal(joined.trajectory.as_matrices(), single.trajectory.as_matrices())


def test_too_short_to_shard(sim):
    seq = open_sequence(sim)
    _, last, _ = bj.time_range(str(sim))
    with pytest.raises(ConfigError, match=r"shorter than their overlap of 50 windows; use "
                                          r"shard_us >= 1000000"):
        plan_vo_shards(seq, None, 600_000, last, warmup_us=WARMUP_US)
    with pytest.raises(ConfigError, match="overlap of 1 windows of 20000 us is too short"):
        plan_vo_shards(open_sequence(sim), None, SHARD_US, last, warmup_us=0, overlap_windows=1)
    # a recording that ends within the probe (the first 200 ms): one shard, the single run
    cfg = default_vo_options()
    cfg["vo"] = dataclasses.replace(cfg["vo"], window_probe_us=4_000_000)
    plan = plan_vo_shards(open_sequence(sim), cfg, SHARD_US, last, warmup_us=0)
    assert len(plan.shards) == 1


def test_join_refuses_missing_shards(sim, runs):
    _, _, _, plan = runs
    seq = open_sequence(sim)
    shards = [run_vo_shard(open_sequence(sim), None, plan, k) for k in (0, 2)]
    with pytest.raises(TrajectoryError, match=r"join: expected shards 0\.\.2, got \[0, 2\]"):
        join_vo_shards(seq, None, plan, shards)
