"""``pcaflow info PATH``: what a recording holds."""

from __future__ import annotations

import json

from pcaflow.apps.common import Progress, add_reader_options, add_verbosity_options, quiet, reader_options
from pcaflow.datasets.info import sequence_info
from pcaflow.datasets.registry import SUPPORTED, open_sequence


def add_parser(sub) -> None:
    p = sub.add_parser("info", help="sensor size, event count, duration, rates and what else a "
                       "sequence carries",
                       description="Print sensor size and where it came from (option, header "
                       "field, chip or plugin table, default), event count, duration, mean and "
                       "peak event rate (the busiest of ~10 ms bins tiling the recording), "
                       "polarity balance, largest coordinates, "
                       "whether the sequence has calibration, IMU, frames, triggers and "
                       "ground-truth poses, and the counted repairs and skipped records. "
                       f"Readable: {SUPPORTED}.")
    p.add_argument("path", help="event file or sequence directory")
    p.add_argument("--json", action="store_true", help="print the numbers as one JSON object")
    add_reader_options(p)
    add_verbosity_options(p)
    p.set_defaults(run=run)


def run(args) -> int:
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
    print(f"calibration     {'yes' if info['calibration'] else 'no'}")
    print(f"IMU             {info['imu_samples'] or 'no'}{' samples' if info['imu_samples'] else ''}")
    print(f"frames          {info['frames'] or 'no'}")
    print(f"triggers        {info['triggers'] or 'no'}")
    print(f"ground truth    {info['groundtruth_poses'] or 'no'}{' poses' if info['groundtruth_poses'] else ''}")
    print(f"repairs         {_counts(info['repairs'])}")
    print(f"skipped         {_counts(info['skipped'])}")
    shown = {"path", "sensor", "sensor_source", "events", "t_first_us", "t_last_us", "duration_s",
             "mean_rate_ev_s", "peak_rate_ev_s", "peak_window_s", "positive_fraction", "max_x", "max_y",
             "calibration", "imu_samples", "frames", "triggers", "groundtruth_poses", "repairs",
             "skipped", "meta_sensor_source"}
    for k, v in info.items():
        if k not in shown:
            print(f"{k:<15} {v}")
    return 0


def _counts(counts: dict) -> str:
    """``name n, name n`` of a repairs / skipped dict (``none`` when all are zero)."""
    text = ", ".join(f"{k.replace('_', ' ')} {v:,}" for k, v in counts.items() if v)
    return text or "none"
