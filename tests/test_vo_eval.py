"""``pcaflow vo-eval``: the simulated runs through the ideal and the realistic sensor, the twin
summary, and the report the real CLI writes.

Measured on seed 0, 0.5 s (the defaults run 2 s): checkerboard 6-DoF, visual ATE 0.52 % (ideal)
and 0.44 % (davis240c) of the path after Sim(3), anchored rotation 0.19° and 0.12°, solver
planar on both; boxes 6-DoF, the probe takes the general model on both (planar / general
residual ratio 2.32 and 1.71) and the run's check keeps the planar run, ATE 1.95 % and
1.06 %. The thresholds hold those with a margin of 1.5x or more.
"""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from pcaflow.apps.vo_report import (DEFAULT_PRESETS, check_presets, preset_description,
                                    sim_cases, simulated_rows, twin_summary)
from pcaflow.errors import ConfigError


def test_default_cases_are_every_scene_motion_through_both_sensors():
    cases = sim_cases()
    assert DEFAULT_PRESETS == ("ideal", "davis240c")
    for preset in DEFAULT_PRESETS:
        for motion in ("6dof", "rotation", "translation"):
            assert ("checkerboard", preset, motion) in cases
        assert ("boxes", preset, "6dof") in cases
    assert len(cases) == 8 and len(set(cases)) == 8


def test_twin_summary_sets_the_preset_means_beside_the_ideal_ones():
    def row(scene, preset, seed, ate, rot, om):
        return {"scene": scene, "preset": preset, "motion": "6dof", "seed": seed,
                "vis_ate_pct": ate, "vis_rot_anchored_deg": rot, "omega_err_pct": om}
    rows = [row("checkerboard", "ideal", 0, 0.5, 0.4, 3.0), row("checkerboard", "ideal", 1, 0.7, 0.6, 5.0),
            row("checkerboard", "davis240c", 0, 1.0, 1.5, 4.0), row("checkerboard", "davis240c", 1, 2.0, 1.5, 4.0),
            row("boxes", "davis240c", 0, 9.0, 2.0, 15.0)]       # no ideal boxes run: no ratio
    (t,) = twin_summary(rows)
    assert (t["scene"], t["motion"], t["preset"], t["seeds"]) == ("checkerboard", "6dof", "davis240c", 2)
    assert t["vis_ate_pct"] == pytest.approx((0.6, 1.5, 2.5))
    assert t["vis_rot_anchored_deg"] == pytest.approx((0.5, 1.5, 3.0))
    assert t["omega_err_pct"] == pytest.approx((4.0, 4.0, 1.0))


def test_presets_are_checked_and_described_from_the_simulator():
    with pytest.raises(ConfigError, match="unknown sensor preset 'davis999'; expected ideal or one of davis240c"):
        check_presets(("ideal", "davis999"))
    text = preset_description("davis240c")
    assert "distortion radtan" in text and "dist_coeffs (-0.368, 0.151" in text
    assert "hot_pixel_fraction 0.0005" in text and "timestamp_jitter_us 3" in text
    assert "pinhole" in preset_description("ideal")


@pytest.mark.slow
def test_realistic_checkerboard_runs_beside_the_ideal_one():
    rows = simulated_rows([("checkerboard", "ideal", "6dof"), ("checkerboard", "davis240c", "6dof")],
                          seeds=(0,), duration_s=0.5, log=lambda msg: None)
    ideal, real = rows
    assert (ideal["preset"], real["preset"]) == ("ideal", "davis240c")
    # the same motion (same seed) through another sensor: other events, another estimate
    assert ideal["events"] != real["events"] and ideal["vis_ate_pct"] != real["vis_ate_pct"]
    for r in rows:
        assert r["solver"] == "planar" and r["scene_model"][0] == "planar"
        assert r["vis_ate_pct"] <= 1.0 and r["vis_rot_anchored_deg"] <= 0.3
        assert "vi_scale" in r and abs(r["vi_scale"] - 1) <= 0.05


@pytest.mark.slow
def test_cli_reports_the_boxes_twins_with_the_chosen_solver(tmp_path):
    out = tmp_path / "vo.md"
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "vo-eval", "--seeds", "0",
                          "--duration", "0.5", "--scenes", "boxes", "--ecd", tmp_path / "none",
                          "--out", out], capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr
    text = out.read_text()
    assert "`pcaflow vo-eval --seeds 0 --presets ideal davis240c --scenes boxes`" in text
    tables = {}
    for preset in ("ideal", "davis240c"):
        section = text.split(f"## Simulated boxes, sensor `{preset}`", 1)[1].split("\n\n", 2)[1]
        (row,) = [line for line in section.splitlines() if line.startswith("| 6dof | 0 |")]
        cells = [c.strip() for c in row.strip("|").split("|")]
        tables[preset] = cells
        # the probe chose the general model (its planar / general ratio), whose windows then
        # disagreed beyond their covariances: the planar run was kept (run_vo's check)
        # (its ratio, measured 1.68 with 0.1 depth cells, is >= vo.scene_model_ratio by the label)
        assert cells[7].startswith("general → planar (")
        assert float(cells[3]) <= 3.0        # visual ATE %, measured 1.95 / 1.06
    assert tables["ideal"][3] != tables["davis240c"][3]
    summary = [line for line in text.splitlines() if line.startswith("| boxes | 6dof | davis240c |")]
    (line,) = summary
    ate = [float(v) for v in line.split("|")[4].split("/")]
    assert ate[:2] == [float(tables["ideal"][3]), float(tables["davis240c"][3])]
    assert math.isclose(ate[2], ate[1] / ate[0], abs_tol=0.006)


def test_cli_unknown_preset_is_one_line(tmp_path):
    res = subprocess.run([sys.executable, "-m", "pcaflow.apps.cli", "vo-eval", "--presets", "ideal",
                          "davis999", "--out", tmp_path / "vo.md"], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "unknown sensor preset 'davis999'" in res.stderr and not (tmp_path / "vo.md").exists()
