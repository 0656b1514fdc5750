"""``pcaflow info PATH``: what a recording holds."""

from __future__ import annotations

import json

from pcaflow.apps.common import Progress, add_reader_options, add_verbosity_options, quiet, reader_options
from pcaflow.datasets.info import HOT_PIXEL_FACTOR, HOT_PIXEL_MIN_EVENTS, sequence_info
from pcaflow.datasets.formats.flow_file import INFO_QUANTILES, flow_file_info, is_flow_file
from pcaflow.datasets.registry import SUPPORTED, open_sequence
from pcaflow.errors import ConfigError


def add_parser(sub) -> None:
    p = sub.add_parser("info", help="sensor size, event count, duration, rates and what else a "
                       "sequence carries",
                       description="Print sensor size and where it came from (option, header "
                       "field, chip or plugin table, default), event count, duration, mean and "
                       "peak event rate (the busiest of ~10 ms bins tiling the recording), "
                       "polarity balance, largest coordinates, "
                       "the calibration (model, fx fy cx cy, distortion coefficients), "
                       "whether the sequence has IMU, frames, triggers and "
                       "ground-truth poses, the counted repairs and skipped records, and the hot "
                       "pixels measured in the per-pixel counts (at least "
                       f"{HOT_PIXEL_MIN_EVENTS} events and more than {HOT_PIXEL_FACTOR:g} x the "
                       "second-busiest of the 8 neighbours); for a simulated sequence also the sensor "
                       "non-idealities its simulation.toml states, beside what is measured. "
                       f"Readable: {SUPPORTED}. A flow file of `pcaflow flow` (.npz, or .h5 "
                       "with its pcaflow_flow_file attribute) gets its own summary: method, "
                       "sensor, rows, time span, the rows with flow and why the others have "
                       "none, the 10 / 50 / 90 % speed and lifetime over the rows with flow, "
                       "and the columns.")
    p.add_argument("path", help="event file, sequence directory, or flow file")
    p.add_argument("--json", action="store_true", help="print the numbers as one JSON object")
    add_reader_options(p)
    add_verbosity_options(p)
    p.set_defaults(run=run)


def run(args) -> int:
    if is_flow_file(args.path):
        return _flow_file(args)
    seq = open_sequence(args.path, **reader_options(args))
    bar = Progress("reading", quiet=quiet(args))   # --quiet: the numbers only
    info = sequence_info(seq, progress=bar, size_from_option=args.sensor is not None)
    bar.close()
    if args.json:
        print(json.dumps(info, indent=2, default=str))
        return 0
    def num(v, fmt):
        return "-" if v is None else format(v, fmt)
    print(f"path            {info['path']}")
    print(f"sensor          {info['sensor']} (from {info['sensor_source']})")
    print(f"events          {info['events']:,}")
    print(f"time            {info['t_first_us']} .. {info['t_last_us']} us")
    print(f"duration        {info['duration_s']:.6f} s")
    print(f"mean rate       {num(info['mean_rate_ev_s'], ',.0f')} ev/s")
    w = info.get("peak_window_s")
    print(f"peak rate       {num(info['peak_rate_ev_s'], ',.0f')} ev/s"
          + (f" (the busiest of the bins of {w * 1e3:.3g} ms tiling the recording)" if w else ""))
    print(f"positive        {num(info['positive_fraction'], '.3f')} of events")
    print(f"largest x, y    {num(info['max_x'], 'd')}, {num(info['max_y'], 'd')}")
    print(f"calibration     {_calibration(info)}")
    if info.get("calib_dist_coeffs"):
        print(f"distortion      " + "  ".join(f"{k} {v:.6g}" for k, v in info["calib_dist_coeffs"].items()))
    print(f"IMU             {info['imu_samples'] or 'no'}{' samples' if info['imu_samples'] else ''}")
    print(f"frames          {info['frames'] or 'no'}")
    print(f"triggers        {info['triggers'] or 'no'}")
    print(f"ground truth    {info['groundtruth_poses'] or 'no'}{' poses' if info['groundtruth_poses'] else ''}")
    print(f"repairs         {_counts(info['repairs'])}")
    print(f"skipped         {_counts(info['skipped'])}")
    print(f"hot pixels      {_hot_pixels(info)}")
    if "sim_preset" in info or any(k.startswith("sim_") for k in info):
        for line in _simulated(info):
            print(line)
    shown = {"path", "sensor", "sensor_source", "events", "t_first_us", "t_last_us", "duration_s",
             "mean_rate_ev_s", "peak_rate_ev_s", "peak_window_s", "positive_fraction", "max_x", "max_y",
             "calibration", "imu_samples", "frames", "triggers", "groundtruth_poses", "repairs",
             "skipped", "meta_sensor_source", "hot_pixels_measured", "hot_pixel_rate_measured_hz",
             "hot_pixels_measured_at_stated"}
    shown |= {k for k in info if k.startswith(("calib_", "sim_"))}
    for k, v in info.items():
        if k not in shown:
            print(f"{k:<15} {v}")
    return 0


def _flow_file(args) -> int:
    """``pcaflow info`` of a flow file (:func:`flow_file_info`)."""
    given = [o for o, v in (("--sensor", args.sensor), ("--sort", args.sort),
                            ("--drop-off-sensor", args.drop_off_sensor)) if v]
    if given:
        raise ConfigError(f"{' and '.join(given)} read events; {args.path} is a flow file of "
                          f"`pcaflow flow`, which holds its events as they were read")
    from pcaflow.flow.result import Reason
    bar = Progress("reading", quiet=quiet(args))
    info = flow_file_info(args.path, progress=bar)
    bar.close()
    names = {r.value: r.name.lower() for r in Reason}
    info["reasons"] = {names.get(k, f"code_{k}"): n for k, n in info["reasons"].items()}
    if args.json:
        print(json.dumps(info, indent=2))
        return 0

    def quantiles(q, scale, unit, fmt):
        if q is None:
            return "-"
        others = ", ".join(f"{p:.0%} {format(v * scale, fmt)}" for p, v in zip(INFO_QUANTILES, q)
                           if p != 0.5)
        return f"median {format(q[INFO_QUANTILES.index(0.5)] * scale, fmt)} {unit} ({others})"
    rows = info["rows"]
    print(f"path            {info['path']}")
    print(f"flow file       {info['layout']}, method {info['method']}")
    print(f"sensor          {info['sensor']}")
    print(f"events          {rows:,} (one row per input event)")
    if rows:
        print(f"time            {info['t_first_us']} .. {info['t_last_us']} us")
        print(f"duration        {info['duration_s']:.6f} s")
        print(f"with flow       {info['with_flow']:,} ({info['with_flow_fraction']:.1%})")
    print(f"reasons         {_counts(info['reasons'])}")
    print(f"speed           {quantiles(info['speed_px_s_quantiles'], 1.0, 'px/s', '.4g')}")
    print(f"lifetime        {quantiles(info['lifetime_s_quantiles'], 1e3, 'ms', '.4g')}")
    print(f"columns         {' '.join(info['columns'])}")
    return 0


def _counts(counts: dict) -> str:
    """``name n, name n`` of a repairs / skipped dict (``none`` when all are zero)."""
    text = ", ".join(f"{k.replace('_', ' ')} {v:,}" for k, v in counts.items() if v)
    return text or "none"


def _calibration(info: dict) -> str:
    """``radtan  fx .. fy .. cx .. cy .. (from calib.txt)``, or ``no``."""
    if not info["calibration"]:
        return "no"
    if "calib_model" not in info:
        return "yes"
    return (f"{info['calib_model']}  fx {info['calib_fx']:.6g}  fy {info['calib_fy']:.6g}  "
            f"cx {info['calib_cx']:.6g}  cy {info['calib_cy']:.6g}  (from {info['calib_source']})")


def _hot_pixels(info: dict) -> str:
    """Measured hot pixels, and the stated ones of a simulation beside them."""
    n = info.get("hot_pixels_measured")
    rate = info.get("hot_pixel_rate_measured_hz")
    text = "-" if n is None else f"{n} measured" + (f" at {rate:.3g} Hz" if rate else "")
    if "sim_hot_pixel_count" in info:
        stated_rate = info.get("sim_hot_pixel_rate_hz") or 0.0
        text += (f"; {info['sim_hot_pixel_count']} stated at {stated_rate:.3g} Hz"
                 f" ({info.get('hot_pixels_measured_at_stated', 0)} measured at stated positions)")
    return text


def _simulated(info: dict) -> list[str]:
    """The lines of the non-idealities a simulation.toml states."""
    def get(key, fmt=".3g", unit=""):
        v = info.get(f"sim_{key}")
        return "-" if v is None else f"{format(v, fmt)}{unit}"

    return [
        f"simulated       preset {info.get('sim_preset', '-')} (stated in simulation.toml)",
        f"  background    ON {get('background_on_rate_hz')} Hz, OFF {get('background_off_rate_hz')} "
        f"Hz per pixel",
        f"  leak          {get('leak_rate_hz')} Hz per pixel",
        f"  threshold     C {get('contrast_threshold')}, sigma {get('contrast_sigma')}",
        f"  refractory    {get('refractory_us', 'd')} us",
        f"  timestamps    jitter {get('timestamp_jitter_us')} us, tick {get('timestamp_tick_us', 'd')} us",
    ]
