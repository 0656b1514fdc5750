"""The built-in simulated sequence: an event camera over a textured plane (ESIM-style).

A camera (pinhole, or with a radial-tangential or equidistant lens) moves along a smooth
analytic 6-DoF trajectory in front of a textured plane (:mod:`~pcaflow.datasets.sim.motion`,
:mod:`~pcaflow.datasets.sim.scene`), or watches the paper's two-stripes scene. The log
intensity of every sensor pixel is rendered along that pixel's ray (so through a lens the
events are in distorted pixels) at adaptively chosen times so that no scene point moves more
than ``max_px_per_sample`` pixels between consecutive samples (measured on a grid of the
image, :mod:`~pcaflow.datasets.sim.render`); a pixel is rendered only at the samples where it
can cross a threshold, which gives the same events as rendering it at every sample
(:func:`_fire_scene`); events are the threshold crossings of the
piecewise-linear log intensity, with per-pixel threshold mismatch, a refractory period and leak
events, plus background activity, hot pixels, timestamp jitter and readout quantization
(:mod:`~pcaflow.datasets.sim.events`); :data:`SENSOR_PRESETS` holds a DAVIS240C, a DAVIS346,
a Prophesee Gen3 VGA and a Prophesee IMX636 HD.
Everything is drawn from one seed: the same options give identical output.

Ground truth, all from the same analytic trajectory:
  per event: the motion field at the event's pixel and time, its projection on the
  log-intensity gradient (normal flow) and the lifetime ``1 / |normal flow|`` (s), in distorted
  pixels (px/s) and in normalized camera coordinates (1/s), the depth of the seen point (m) and
  the event's source (signal, background activity, hot pixel);
  camera poses ``T_w_c`` (``groundtruth_rate_hz``) and IMU samples (``imu_rate_hz``).

:func:`simulate` returns it all in memory; :func:`write_simulation` writes the Event Camera
Dataset layout plus ``groundtruth_flow.npz`` and ``simulation.toml``; :func:`run_simulation`
does both; :func:`stream_simulation` (the ``pcaflow simulate`` command) writes the same files
in bounded memory, in time-ordered chunks as the events are made (:mod:`~pcaflow.datasets.
sim.stream`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from pathlib import Path
from collections.abc import Iterator
from typing import Any, Callable

import numpy as np

from pcaflow.atomic import atomic_dir, atomic_open
from pcaflow.calib import CameraModel, write_ecd_calib
from pcaflow.calib.distortion import COEFF_COUNTS
from pcaflow.config import apply_overrides, load_toml, to_toml
from pcaflow.datasets.events import EventArray
from pcaflow.datasets.imu import ImuSamples
from pcaflow.datasets.sim import events as sim_events
from pcaflow.datasets.sim import motion as sim_motion
from pcaflow.datasets.sim import render as sim_render
from pcaflow.datasets.sim import scene as sim_scene
from pcaflow.datasets.sim import stream as sim_stream
from pcaflow.datasets.sim import surfaces as sim_surfaces
from pcaflow.datasets.trajectory import Trajectory
from pcaflow.errors import ConfigError, EventFileError

#: Initial capacity of the event buffer (it doubles when a sample interval needs more).
_INITIAL_EVENT_CAPACITY = 1 << 20
#: Samples per batch of :func:`_fire_scene`, and per call of its kernel.
_FIRE_BATCH_SAMPLES = 256
_FIRE_CALL_SAMPLES = 16
#: Factor on the texture motion per sample that :func:`_fire_scene`'s skips assume: 10 % for
#: the displacement between the grid's pixels, 10 % for the scale between them and between the
#: samples.
_SKIP_SAFETY = 1.21
#: :func:`_fire_scene` stops skipping for :data:`_DENSE_BATCHES` batches after a batch in which
#: it rendered more than this fraction of the pixels per sample (a skip test per rendered
#: pixel costs about as much as the render: measured on the 240x180 checkerboard, where ~60 %
#: are rendered and skipping is 1.3-1.5x slower than rendering every pixel).
_SKIP_MAX_RENDERED = 0.35
_DENSE_BATCHES = 8
#: Events per chunk :func:`stream_simulation` writes (and per batch of the signal's spill).
DEFAULT_STREAM_CHUNK_EVENTS = 1 << 20

#: Arrays of ``groundtruth_flow.npz``, one row per event in ``events.txt`` order.
GROUNDTRUTH_FLOW_ARRAYS = ("t_us", "x", "y", "p", "flow_px_s", "normal_flow_px_s", "lifetime_s",
                           "is_noise")
#: Further arrays of ``groundtruth_flow.npz`` (read when present): flow and normal flow in
#: normalized coordinates (N, 2) 1/s, depth (N,) m, source (N,) int8 (:data:`EVENT_SOURCES`),
#: surface (N,) int16 (the id of the surface the event's pixel sees, 0 = background plane),
#: edge_distance_px (N,) float32 (sensor px from the event's pixel to the nearest occlusion
#: boundary at its time, inf beyond :data:`~pcaflow.datasets.sim.render.EDGE_SEARCH_PX`),
#: near_edge (N,) bool (``edge_distance_px <= NEAR_EDGE_PX``). Files written before an array
#: existed lack it; the reader returns what a file has.
GROUNDTRUTH_FLOW_EXTRA_ARRAYS = ("flow_normalized_s", "normal_flow_normalized_s", "depth_m",
                                 "source", "surface", "edge_distance_px", "near_edge")
#: ``near_edge``: an event within this many sensor px of an occlusion boundary (a depth
#: discontinuity between surfaces in the image at the event's time). 2 px: the reach of a
#: flow estimator's few-pixel neighbourhood, within which it mixes the two sides' motions.
NEAR_EDGE_PX = 2.0
#: ``source`` values: the index of the process an event came from.
EVENT_SOURCES = ("signal", "background", "hot_pixel")

#: Sensor presets: option values of a real camera (see :func:`preset_options`).
#: ``davis240c``: the DAVIS240C of the Event Camera Dataset (Mueggler et al., IJRR 2017): its
#: calib.txt (fx fy cx cy k1 k2 p1 p2 k3) and 240x180 sensor. Noise: per-pixel threshold
#: mismatch sigma 0.035 (the DVS contrast-threshold mismatch of 3.5 % of Brandli et al., JSSC
#: 2014; Lichtsteiner et al., JSSC 2008 give 2.1 % for the DVS128); leak events 0.1 Hz per
#: pixel (v2e's default leak rate, Hu et al., CVPRW 2021); timestamp jitter 3 us (the DAVIS240's
#: 3 us latency, Brandli et al. 2014) on its 1 us clock; background activity 0.1 Hz per pixel
#: split evenly ON/OFF, 0.05 % hot pixels at 50 Hz and the 100 us refractory period are our
#: choices of the right order for a DAVIS indoors (not values from those papers).
#: The DAVIS noise values of the ``davis240c`` preset (sources in its comment below), shared by
#: the DAVIS presets.
_DAVIS_NOISE = dict(contrast_threshold=0.2, contrast_sigma=0.035, refractory_us=100,
                    noise_rate_hz=0.1, noise_on_fraction=0.5, hot_pixel_fraction=0.0005,
                    hot_pixel_rate_hz=50.0, leak_rate_hz=0.1, timestamp_jitter_us=3.0,
                    timestamp_tick_us=1)
SENSOR_PRESETS = {
    "davis240c": dict(
        width=240, height=180, fx=199.092366542, fy=198.82882047, cx=132.192071378,
        cy=110.712660011, distortion="radtan",
        dist_coeffs=(-0.368436311798, 0.150947243557, -0.000296130534385, -0.000759431726241, 0.0),
        **_DAVIS_NOISE),
    # ``davis346``: the left DAVIS346 of MVSEC (Zhu et al., RA-L 2018), its Kalibr calibration
    # of the indoor_flying sequences (camchain-imucam-indoor_flying.yaml, cam0: equidistant,
    # fitted by Kalibr as the MVSEC calibration page says for its DAVIS cameras), 346x260.
    # Noise: the davis240c values (a DAVIS of the same family; no per-sensor figures of the
    # DAVIS346 in the papers cited above), our choice.
    "davis346": dict(
        width=346, height=260, fx=226.38018519795807, fy=226.15002947047415,
        cx=173.6470807871759, cy=133.73271487507847, distortion="equidistant",
        dist_coeffs=(-0.048031442223833355, 0.011330957517194437, -0.055378166304281135,
                     0.021500973881459395),
        **_DAVIS_NOISE),
    # ``gen3_vga``: the left Prophesee Gen3.1 VGA event camera of DSEC (Gehrig et al., RA-L
    # 2021), 640x480, intrinsics and radtan k1 k2 p1 p2 of cam0 in the cam_to_cam.yaml of the
    # zurich_city_04 / 05 / 11 sequences (the distorted camera, not camRect0; k3 = 0 as calib.txt
    # writes it). Noise values are
    # our choices for a Prophesee sensor, not from a paper: C 0.25 with sigma 0.03, background
    # 0.05 Hz per pixel, 0.02 % hot pixels at 20 Hz, refractory 50 us, no leak, jitter 1 us.
    "gen3_vga": dict(
        width=640, height=480, fx=553.4686750102932, fy=553.3994078799127,
        cx=346.65339162053317, cy=216.52092103243012, distortion="radtan",
        dist_coeffs=(-0.09356476362537607, 0.19445779814646236, 7.642434980998821e-05,
                     0.0019563864604273664, 0.0),
        contrast_threshold=0.25, contrast_sigma=0.03, refractory_us=50, noise_rate_hz=0.05,
        noise_on_fraction=0.5, hot_pixel_fraction=0.0002, hot_pixel_rate_hz=20.0,
        leak_rate_hz=0.0, timestamp_jitter_us=1.0, timestamp_tick_us=1),
    # ``imx636``: a Prophesee EVK4 HD (Sony IMX636, 1280x720, 4.86 um pixels; the event cameras
    # of M3ED, Chaney et al., CVPRW 2023, which publishes Kalibr radtan calibrations only inside
    # its HDF5 files). The lens is our choice of a usual one: fx = fy = 1030 px (a 5 mm lens on
    # 4.86 um pixels, 64 deg horizontal field of view), principal point a few px off centre,
    # radtan k1 -0.08, k2 0.10 (mild barrel). Noise: the gen3_vga choices.
    "imx636": dict(
        width=1280, height=720, fx=1030.0, fy=1030.0, cx=643.0, cy=358.0, distortion="radtan",
        dist_coeffs=(-0.08, 0.10, 0.0, 0.0, 0.0),
        contrast_threshold=0.25, contrast_sigma=0.03, refractory_us=50, noise_rate_hz=0.05,
        noise_on_fraction=0.5, hot_pixel_fraction=0.0002, hot_pixel_rate_hz=20.0,
        leak_rate_hz=0.0, timestamp_jitter_us=1.0, timestamp_tick_us=1),
}


@dataclasses.dataclass(frozen=True)
class SimulatorOptions:
    """Every option of the simulator (saved as ``simulation.toml``). Units in the names.

    Scene and motion:
      ``scene``: ``checkerboard``, ``shapes``, ``natural`` (textured plane), ``boxes`` (the
        checkerboard plane with textured boxes standing on it: depth and occlusion,
        :mod:`~pcaflow.datasets.sim.surfaces`) or ``stripes`` (two bands of stripes moving at
        166.7 and 83.3 px/s, static camera).
      ``cards`` (the checkerboard plane with textured cards floating in front of it at
        different depths, fronto-parallel or tilted, :func:`~pcaflow.datasets.sim.surfaces.
        cards_scene`): ``card_count`` cards, 4 (0..8), each in its own depth layer 0.1-0.45
        ``plane_depth_m`` in front of the plane (the clearance rule of the boxes holds).
      ``box_count``: boxes of the ``boxes`` scene, 5 (0..12); ``box_height_fraction``: height
        of the tallest possible box as a fraction of ``plane_depth_m``, 0.35 (heights are drawn
        in [0.5, 1] times it; the camera must stay 0.25 ``plane_depth_m`` in front of every
        box top along the whole motion, else ConfigError).
      ``motion``: ``translation``, ``rotation`` (pure rotation but for 2 cm of translation),
        ``6dof`` or ``forward`` (along the optical axis: expansion); ignored by ``stripes``.
      ``motion_speed_scale``: multiplies the preset's frequencies (image speeds scale with it:
        6dof on 240x180 has a median of ~170 px/s at 1, a few px/s at 0.05, ~2500 px/s at 15).
      ``plane_depth_m``: nominal distance of the camera from the plane, 2.0 m.
      ``duration_s``: 2.0 s; ``seed``: 0; ``t0_us``: time of the first sample, 1_000_000 us
        (non-zero on purpose: code must not assume time starts at 0).
    Camera: ``width`` x ``height`` = 240 x 180 px; ``fx``, ``fy``
      default to 200 px scaled by ``width / 240``; ``cx``, ``cy`` to the image centre
      ``((width - 1) / 2, (height - 1) / 2)`` (pixel centres at integer coordinates);
      ``distortion``: ``none`` (pinhole, the default), ``radtan`` (OpenCV ``k1 k2 p1 p2 [k3]``,
      as the ECD calib.txt) or ``equidistant`` (Kannala-Brandt / OpenCV fisheye ``k1 k2 k3
      k4``), ``dist_coeffs`` its coefficients (:class:`~pcaflow.calib.CameraModel`).
    Events (the first four keep the values of the ideal simulator; every other non-ideality
    is off by default):
      ``contrast_threshold``: nominal C of both polarities, 0.2 (log intensity);
      ``contrast_sigma``: std of the per-pixel thresholds around C, 0.03;
      ``contrast_min``: thresholds are clipped below at 0.01;
      ``refractory_us``: 100 us (signal and leak events; not background or hot pixels);
      ``noise_rate_hz``: background activity, 0.1 events/pixel/s, ON with probability
      ``noise_on_fraction`` (0.5);
      ``hot_pixel_fraction``: fraction of pixels that are hot, 0; each fires ON events at
      ``hot_pixel_rate_hz`` (100 Hz);
      ``leak_rate_hz``: leak (ON) events per static pixel per second, 0;
      ``timestamp_jitter_us``: std of Gaussian timestamp jitter, 0 us;
      ``timestamp_tick_us``: readout clock, 1 us (timestamps are multiples of it after
      ``t0_us``: events in one tick share a timestamp);
      ``max_px_per_sample``: largest image motion between two samples, 0.2 px;
      ``max_sample_interval_s``: longest interval between samples, 2 ms.
    ``preset``: name of the :data:`SENSOR_PRESETS` entry the values came from, or ``""``
      (a record only: :func:`preset_options` sets the values).
    Ground truth and IMU:
      ``groundtruth_rate_hz``: 200 Hz poses; ``imu_rate_hz``: 1000 Hz;
      ``gyro_noise_density``: 1.7e-4 rad/s/sqrt(Hz), ``accel_noise_density``: 2.0e-3
      m/s^2/sqrt(Hz) (white noise, per-sample std = density * sqrt(rate));
      ``gyro_bias_rad_s``, ``accel_bias_m_s2``: constant biases, zero.
    """

    scene: str = "checkerboard"
    motion: str = "6dof"
    duration_s: float = 2.0
    seed: int = 0
    t0_us: int = 1_000_000
    width: int = 240
    height: int = 180
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    plane_depth_m: float = 2.0
    motion_speed_scale: float = 1.0
    contrast_threshold: float = 0.2
    contrast_sigma: float = 0.03
    contrast_min: float = 0.01
    refractory_us: int = 100
    noise_rate_hz: float = 0.1
    max_px_per_sample: float = 0.2
    max_sample_interval_s: float = 0.002
    groundtruth_rate_hz: float = 200.0
    imu_rate_hz: float = 1000.0
    gyro_noise_density: float = 1.7e-4
    accel_noise_density: float = 2.0e-3
    gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    distortion: str = "none"
    dist_coeffs: tuple[float, ...] = ()
    noise_on_fraction: float = 0.5
    hot_pixel_fraction: float = 0.0
    hot_pixel_rate_hz: float = 100.0
    leak_rate_hz: float = 0.0
    timestamp_jitter_us: float = 0.0
    timestamp_tick_us: int = 1
    preset: str = ""
    box_count: int = 5
    box_height_fraction: float = 0.35
    card_count: int = 4

    def __post_init__(self):
        def bad(name, why):
            raise ConfigError(f"simulator option {name} = {getattr(self, name)!r}: {why}")

        if self.scene not in sim_scene.SCENES:
            bad("scene", f"expected one of {', '.join(sim_scene.SCENES)}")
        if self.motion not in sim_motion.MOTIONS:
            bad("motion", f"expected one of {', '.join(sim_motion.MOTIONS)}")
        for name in ("seed", "t0_us", "width", "height", "refractory_us", "timestamp_tick_us",
                     "box_count", "card_count"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                bad(name, "expected an integer")
            object.__setattr__(self, name, int(v))
        if not (1 <= self.width <= 65535 and 1 <= self.height <= 65535):
            bad("width" if not 1 <= self.width <= 65535 else "height", "expected 1..65535 px")
        if self.seed < 0:
            bad("seed", "expected a non-negative integer")
        if self.t0_us < 0 or self.refractory_us < 0:
            bad("t0_us" if self.t0_us < 0 else "refractory_us", "expected >= 0")
        if not 0 <= self.box_count <= sim_surfaces.MAX_BOXES:
            bad("box_count", f"expected 0..{sim_surfaces.MAX_BOXES}")
        if not 0 <= self.card_count <= sim_surfaces.MAX_CARDS:
            bad("card_count", f"expected 0..{sim_surfaces.MAX_CARDS}")
        if self.timestamp_tick_us < 1:
            bad("timestamp_tick_us", "expected >= 1 us")
        if self.preset not in ("",) + tuple(SENSOR_PRESETS):
            bad("preset", f"expected \"\" or one of {', '.join(SENSOR_PRESETS)}")
        defaults = {"fx": 200.0 * self.width / 240.0, "fy": 200.0 * self.width / 240.0,
                    "cx": (self.width - 1) / 2.0, "cy": (self.height - 1) / 2.0}
        for name, default in defaults.items():
            object.__setattr__(self, name, float(default if getattr(self, name) is None
                                                 else getattr(self, name)))
        floats = ("duration_s", "fx", "fy", "cx", "cy", "plane_depth_m", "motion_speed_scale",
                  "contrast_threshold", "contrast_sigma", "contrast_min", "noise_rate_hz",
                  "max_px_per_sample", "max_sample_interval_s", "groundtruth_rate_hz",
                  "imu_rate_hz", "gyro_noise_density", "accel_noise_density",
                  "noise_on_fraction", "hot_pixel_fraction", "hot_pixel_rate_hz", "leak_rate_hz",
                  "timestamp_jitter_us", "box_height_fraction")
        for name in floats:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not math.isfinite(v):
                bad(name, "expected a finite number")
            object.__setattr__(self, name, float(v))
        for name in ("duration_s", "fx", "fy", "plane_depth_m", "motion_speed_scale",
                     "contrast_threshold", "contrast_min", "max_px_per_sample",
                     "max_sample_interval_s", "groundtruth_rate_hz", "imu_rate_hz"):
            if not getattr(self, name) > 0:
                bad(name, "expected > 0")
        for name in ("contrast_sigma", "noise_rate_hz", "gyro_noise_density", "accel_noise_density",
                     "hot_pixel_rate_hz", "leak_rate_hz", "timestamp_jitter_us"):
            if getattr(self, name) < 0:
                bad(name, "expected >= 0")
        for name in ("noise_on_fraction", "hot_pixel_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                bad(name, "expected a fraction in [0, 1]")
        if not 0.0 < self.box_height_fraction < 1.0:
            bad("box_height_fraction", "expected a fraction of plane_depth_m in (0, 1)")
        if self.max_px_per_sample > 1.0:
            bad("max_px_per_sample", "expected at most 1 px (events would skip pixels)")
        for name in ("gyro_bias_rad_s", "accel_bias_m_s2"):
            v = tuple(float(x) for x in np.asarray(getattr(self, name), np.float64).ravel())
            if len(v) != 3 or not all(math.isfinite(x) for x in v):
                bad(name, "expected three finite numbers")
            object.__setattr__(self, name, v)
        if self.distortion not in COEFF_COUNTS or self.distortion not in sim_render.LENS_IDS:
            bad("distortion", "expected none, radtan or equidistant")
        try:
            coeffs = tuple(float(x) for x in np.asarray(self.dist_coeffs, np.float64).ravel())
        except (TypeError, ValueError):
            bad("dist_coeffs", "expected numbers")
        object.__setattr__(self, "dist_coeffs", coeffs)
        if self.distortion == "radtan" and len(coeffs) not in (4, 5):
            bad("dist_coeffs", "radtan takes k1 k2 p1 p2 [k3]")
        self.camera()  # the camera's own checks (coefficient counts, plausible intrinsics)
        if self.scene == "stripes" and self.distortion != "none":
            bad("distortion", "the stripes scene is a 2-D image; it has no lens")

    def camera(self) -> CameraModel:
        """The simulated camera (:class:`~pcaflow.calib.CameraModel`, with its lens)."""
        return CameraModel(self.width, self.height, self.fx, self.fy, self.cx, self.cy,
                           self.distortion, self.dist_coeffs)


def preset_options(preset: str = "", **options) -> SimulatorOptions:
    """Options of sensor preset ``preset`` (:data:`SENSOR_PRESETS`; ``""``: the defaults),
    with ``options`` (any :class:`SimulatorOptions` field) replacing the preset's values; a
    ``distortion`` other than the preset's, given without ``dist_coeffs``, drops the preset's
    coefficients (they belong to its lens model)."""
    if preset and preset not in SENSOR_PRESETS:
        raise ConfigError(f"unknown sensor preset {preset!r}; expected one of "
                          f"{', '.join(SENSOR_PRESETS)}")
    names = {f.name for f in dataclasses.fields(SimulatorOptions)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise ConfigError(f"unknown simulator option {unknown[0]!r} (known: {', '.join(sorted(names))})")
    base = SENSOR_PRESETS.get(preset, {})
    values = {**base, **options}
    if ("distortion" in options and "dist_coeffs" not in options
            and options["distortion"] != base.get("distortion", options["distortion"])):
        # the preset's coefficients belong to its own lens model, not to the one asked for
        values.pop("dist_coeffs", None)
    return SimulatorOptions(**{**values, "preset": preset})


@dataclasses.dataclass(frozen=True, eq=False)
class SimulationResult:
    """A simulated sequence in memory.

    ``events``: all events, time-sorted (ties keep generation order: signal events by sample
    interval then row-major pixel, then noise),
    ``t`` in us from ``options.t0_us``. Per-event ground truth, one row per event:
    ``flow_px_s`` (N, 2) motion field at the event's pixel and time, px/s;
    ``normal_flow_px_s`` (N, 2) its projection on the log-intensity gradient, px/s;
    ``lifetime_s`` (N,) ``1 / |normal flow|``, s (inf where the normal flow is 0, NaN where the
    gradient is 0); ``is_noise`` (N,) background-activity and hot-pixel events (their ground
    truth is the scene's at that pixel and time, not the cause of the event); ``source`` (N,)
    int8 index into :data:`EVENT_SOURCES`. Pixel quantities are in distorted pixels (the
    sensor's); ``flow_normalized_s``, ``normal_flow_normalized_s`` (N, 2) are the same in
    normalized camera coordinates, 1/s (the normal there is the gradient with respect to the
    normalized coordinates, ``J^T`` times the pixel gradient with ``J = dpx/dn``: it maps like
    a covector, not like the pixel normal flow); ``depth_m`` (N,) the camera-frame depth of the
    point seen (NaN for the 2-D stripes scene); ``surface`` (N,) int16 the id of the surface
    the event's pixel sees (0: the background plane; box faces from 1, see
    :mod:`~pcaflow.datasets.sim.surfaces`), whose motion field and gradient the ground truth
    is; ``edge_distance_px`` (N,) float32 the distance (sensor px) from the event's pixel to
    the nearest occlusion boundary in the image at the event's time (inf if none within
    :data:`~pcaflow.datasets.sim.render.EDGE_SEARCH_PX`, and for the plane scenes and stripes,
    which have none; :meth:`~pcaflow.datasets.sim.render.SceneRenderer.edge_distance_px`),
    ``near_edge`` (N,) bool ``edge_distance_px <= NEAR_EDGE_PX``, to score flow near
    occlusions apart. Ground truth is taken at the reported (jittered, quantized) timestamp.
    ``contrast_pos``, ``contrast_neg`` (H, W): the per-pixel thresholds; ``hot_pixels`` (K,)
    row-major indices of the hot pixels; ``sensor_info``: the sensor's noise description
    (written as the ``[sensor]`` table of ``simulation.toml``).
    ``camera``; ``groundtruth``: ``T_w_c`` poses; ``imu``: gyro / accelerometer in the camera
    frame. Diagnostics: ``motion`` (the analytic trajectory, times in s since ``t0_us``),
    ``sample_times_s`` (render times, s since ``t0_us``), ``sample_max_displacement_px`` (per
    interval), ``scene_info`` (the scene description, written as the ``[scene]`` table of
    ``simulation.toml``: texture, stripes or boxes facts).
    """

    events: EventArray
    camera: CameraModel
    groundtruth: Trajectory
    imu: ImuSamples
    flow_px_s: np.ndarray
    normal_flow_px_s: np.ndarray
    lifetime_s: np.ndarray
    is_noise: np.ndarray
    source: np.ndarray
    flow_normalized_s: np.ndarray
    normal_flow_normalized_s: np.ndarray
    depth_m: np.ndarray
    surface: np.ndarray
    edge_distance_px: np.ndarray
    near_edge: np.ndarray
    contrast_pos: np.ndarray
    contrast_neg: np.ndarray
    hot_pixels: np.ndarray
    sensor_info: dict[str, Any]
    options: SimulatorOptions
    motion: sim_motion.CameraMotion
    sample_times_s: np.ndarray
    sample_max_displacement_px: np.ndarray
    scene_info: dict[str, Any]

    def normal_flow_at(self, t_us, index=None) -> np.ndarray:
        """Normal flow (N, 2) px/s of events at other times: the motion field at each event's
        pixel at ``t_us`` (int64 µs, one per event, same time base as the events), projected on
        the event's own normal direction (that of ``normal_flow_px_s``, the intensity gradient
        at the event's time: the edge that made it). ``index``: the events (default all), in
        the order of ``t_us``. Used to score a flow estimate at the time it describes
        (``FlowResult.t_ref_us``); ``t_us = events.t`` gives ``normal_flow_px_s`` back.
        """
        idx = np.arange(len(self.events)) if index is None else np.asarray(index)
        t_us = np.asarray(t_us, np.int64)
        if t_us.shape != idx.shape:
            raise ValueError(f"normal_flow_at: {t_us.shape[0] if t_us.ndim else 1} times for "
                             f"{idx.shape[0]} events")
        renderer, _, _ = _scene(self.options, _rngs(self.options.seed))
        flow = renderer.flow_and_gradient(self.events.x[idx], self.events.y[idx],
                                          (t_us - self.options.t0_us) * 1e-6)
        if flow is None:
            raise _no_ray(self.options, float("nan"))
        n = self.normal_flow_px_s[idx]
        with np.errstate(divide="ignore", invalid="ignore"):
            unit = n / np.hypot(n[:, 0], n[:, 1])[:, None]
        return np.einsum("ni,ni->n", flow[0], unit)[:, None] * unit


# -- simulation ------------------------------------------------------------------------------
def _rngs(seed: int) -> dict[str, np.random.Generator]:
    # appended streams leave the earlier ones unchanged (spawned children depend on their index)
    names = ("texture", "motion", "thresholds", "noise", "imu", "hot_pixels", "leak", "timing",
             "boxes", "cards")
    seeds = np.random.SeedSequence(seed).spawn(len(names))
    return {n: np.random.default_rng(s) for n, s in zip(names, seeds)}


def _scene(opt: SimulatorOptions, rngs):
    """(renderer, motion, scene_info) for the options."""
    if opt.scene == "stripes":
        scene = sim_scene.stripes_scene(opt.height)
        info = {"kind": "stripes", "period_px": scene.period_px, "edge_px": scene.edge_px,
                "bands": [dict(name=b.name, rows=(b.row_start, b.row_stop), speed_px_s=b.speed_px_s,
                               lifetime_s=b.lifetime_s) for b in scene.bands]}
        return (sim_render.StripesRenderer(scene, opt.width, opt.height, opt.fx, opt.fy),
                sim_motion.static_motion(opt.plane_depth_m), info)
    motion = sim_motion.preset_motion(opt.motion, rngs["motion"], opt.plane_depth_m,
                                      opt.motion_speed_scale)
    frames = {"plane_depth_m": opt.plane_depth_m, "R_w_P": sim_motion.R_W_P.tolist(),
              "p_w_P": motion.p_w_P.tolist()}
    if opt.scene in ("boxes", "cards"):
        if opt.scene == "boxes":
            scene = sim_surfaces.boxes_scene(rngs["boxes"], rngs["texture"], opt.plane_depth_m,
                                             opt.box_count, opt.box_height_fraction)
            what = f"box_height_fraction {opt.box_height_fraction}"
        else:
            scene = sim_surfaces.cards_scene(rngs["cards"], rngs["texture"], opt.plane_depth_m,
                                             opt.card_count)
            what = f"card_count {opt.card_count}"
        try:
            sim_surfaces.check_clearance(scene, motion)
        except ConfigError as exc:
            raise ConfigError(f"scene {opt.scene!r}, motion {opt.motion!r}, plane_depth_m "
                              f"{opt.plane_depth_m}, {what}: {exc}") from None
        info = {**scene.info(), **frames}
    else:
        texture = sim_scene.make_texture(opt.scene, rngs["texture"])
        scene = sim_surfaces.plane_scene(texture)
        info = {"kind": "plane", "texture": texture.name, "texel_m": texture.texel_m,
                "period_m": texture.period_m, **frames}
    camera = opt.camera()
    lut = camera.undistortion_lut()
    if not np.all(np.isfinite(lut)):
        y, x = np.argwhere(~np.all(np.isfinite(lut), axis=2))[0]
        raise ConfigError(f"the {camera.distortion} lens {camera.dist_coeffs} cannot be inverted "
                          f"at pixel ({x}, {y}) (beyond the fold of the distortion polynomial)")
    return sim_render.SceneRenderer(motion, scene, camera), motion, info


class _EventBuffer:
    """Growable output arrays for :func:`sim_events._events_kernel` and
    :func:`sim_render._fire_kernel` (``m``: the sample of each event, the latter's only)."""

    def __init__(self, capacity: int):
        self.n = 0
        self._alloc(capacity)

    def _alloc(self, capacity: int):
        old = getattr(self, "t", None)
        new = (np.empty(capacity, np.int64), np.empty(capacity, np.uint16),
               np.empty(capacity, np.uint16), np.empty(capacity, np.int8),
               np.empty(capacity, np.int64))
        if old is not None:
            for a, b in zip(new, (self.t, self.x, self.y, self.p, self.m)):
                a[:self.n] = b[:self.n]
        self.t, self.x, self.y, self.p, self.m = new

    def sort_sweep(self, start: int, width: int, height: int) -> None:
        """Put the events from ``start`` on in the order of a sweep sample by sample, row by
        row, pixel by pixel (``m`` holds each event's sample); a pixel's crossings of one
        sample keep their order (a stable sort)."""
        key = (self.m[start:self.n] * height + self.y[start:self.n]) * width + self.x[start:self.n]
        order = np.argsort(key, kind="stable") + start
        for a in (self.t, self.x, self.y, self.p):
            a[start:self.n] = a[order]

    def grow(self):
        self._alloc(2 * len(self.t))


def _no_ray(opt, t_s):
    return ConfigError(f"at t = {t_s:.6f} s a pixel's ray does not meet the plane in front of the "
                       f"camera (motion {opt.motion!r} too large for this field of view)")


def _sample_and_fire(opt: SimulatorOptions, renderer, c_pos, c_neg, rng_leak, progress,
                     spill: sim_stream.SignalSpill, batch_events: int):
    """Render every pixel at adaptive times (:func:`_next_sample`) from 0 to ``duration_s``
    and spill the threshold crossings (the stripes scene; surface scenes: :func:`_fire_scene`).
    The crossings go to ``spill`` in batches of
    at least ``batch_events`` (whole intervals). Returns ``(times, displacements, stats)``
    (:func:`_render_stats`: every pixel rendered at every sample).
    """
    H, W = opt.height, opt.width
    L_prev, L_new = np.empty((H, W)), np.empty((H, W))
    if renderer.render(0.0, L_prev) < 0:
        raise _no_ray(opt, 0.0)
    renderer.commit()
    ref = L_prev.copy()
    drift = np.zeros((H, W))
    if opt.leak_rate_hz > 0:
        drift[:] = opt.leak_rate_hz * opt.contrast_threshold
        ref -= sim_events.leak_reference_offsets(rng_leak, c_pos)
    last_us = np.full((H, W), sim_events.NEVER_US, np.int64)
    buf = _EventBuffer(min(_INITIAL_EVENT_CAPACITY, 2 * batch_events))
    times, disps = [0.0], []
    T = opt.duration_s
    t, next_report = 0.0, 0.0
    while t < T:
        t1, disp = _next_sample(opt, renderer, t, lambda t1: renderer.render(t1, L_new))
        renderer.commit()
        sim_events.threshold_crossings(L_prev, L_new, drift, t, t1, ref, c_pos, c_neg, last_us,
                                       opt.refractory_us, opt.t0_us, buf)
        times.append(t1)
        disps.append(disp)
        L_prev, L_new = L_new, L_prev
        t = t1
        if buf.n >= batch_events and t < T:
            # later intervals start at t1: their events are no earlier than this (1 us margin
            # for the rounding of a crossing's time)
            spill.append(buf.t[:buf.n], buf.x[:buf.n], buf.y[:buf.n], buf.p[:buf.n],
                         opt.t0_us + int(math.floor(t1 * 1e6)) - 1)
            buf.n = 0
        if progress is not None and t / T >= next_report:
            progress(t / T)
            next_report = t / T + 0.01
    spill.append(buf.t[:buf.n], buf.x[:buf.n], buf.y[:buf.n], buf.p[:buf.n], None)
    return np.array(times), np.array(disps), _render_stats(
        len(times) * H * W, len(times) * H * W, 0)


def _next_sample(opt: SimulatorOptions, renderer, t: float, attempt) -> tuple[float, float]:
    """``(t1, displacement)``: the sample after ``t``. The interval is chosen from the
    motion-field speed at ``t`` (90 % of ``max_px_per_sample``) and accepted only if
    ``attempt(t1)`` (render or measure at ``t1``: the largest displacement since ``t``, px;
    negative if a ray meets no surface) is within the bound; otherwise it is shortened."""
    T, bound = opt.duration_s, opt.max_px_per_sample
    speed = renderer.speed_bound_px_s(t)
    if not math.isfinite(speed):
        raise _no_ray(opt, t)
    dt = min(opt.max_sample_interval_s, 0.9 * bound / speed if speed > 0 else math.inf)
    while True:
        if dt < 1e-9:
            raise ConfigError(f"at t = {t:.6f} s the image moves more than {bound} px in 1 ns "
                              f"(motion too fast to sample)")
        t1 = T if t + dt >= T * (1.0 - 1e-12) else t + dt
        disp = attempt(t1)
        if disp < 0:
            raise _no_ray(opt, t1)
        if disp <= bound:
            return t1, disp
        dt = (t1 - t) * 0.9 * bound / disp


class _Schedule:
    """The sample times of a surface scene, chosen as :func:`_sample_and_fire` chooses them
    (the displacement measured on the renderer's grid), a batch at a time."""

    def __init__(self, opt: SimulatorOptions, renderer):
        self.opt, self.renderer, self.t = opt, renderer, 0.0

    def take(self, count: int) -> dict[str, np.ndarray]:
        """Up to ``count`` more samples: times ``t`` (s), poses ``R``, ``c``, displacement
        since the previous sample ``disp`` (px) and scale (texels per px, :meth:`sim_render.
        SceneRenderer.measure`)."""
        opt, renderer = self.opt, self.renderer
        rows = []
        while len(rows) < count and self.t < self.opt.duration_s:
            measured = {}

            def attempt(t1):
                measured["pose"] = renderer.pose(t1)
                measured["disp"], measured["scale"] = renderer.measure(*measured["pose"])
                return measured["disp"]

            t1, disp = _next_sample(opt, renderer, self.t, attempt)
            renderer.commit()
            rows.append((t1, *measured["pose"], disp, measured["scale"]))
            self.t = t1
        return {"t": np.array([r[0] for r in rows]), "R": np.array([r[1] for r in rows]),
                "c": np.array([r[2] for r in rows]), "disp": np.array([r[3] for r in rows]),
                "scale": np.array([r[4] for r in rows])}


def _fire_scene(opt: SimulatorOptions, renderer, c_pos, c_neg, rng_leak, progress,
                spill: sim_stream.SignalSpill, batch_events: int, skip: bool | None = None):
    """:func:`_sample_and_fire` of a surface scene, rendering each pixel only where it can
    fire (:func:`sim_render._fire_kernel`; the same events).

    The samples come in batches of :data:`_FIRE_BATCH_SAMPLES`; a pixel's skip may reach
    into the next batch, so the texture motion per sample it assumes is bounded over both:
    the largest scale times the largest displacement, times :data:`_SKIP_SAFETY` (for the
    pixels between the grid's and the poses between the samples). ``skip``: None to skip
    where it pays (:data:`_SKIP_MAX_RENDERED`), True / False to skip always / never. Returns
    ``(times, displacements, stats)``, stats as :func:`_render_stats`.
    """
    H, W = opt.height, opt.width
    R0, c0 = renderer.pose(0.0)
    L0 = np.empty((H, W))
    disp0, _ = renderer.measure(R0, c0)
    if disp0 < 0 or not renderer.render_values(R0, c0, L0):
        raise _no_ray(opt, 0.0)
    renderer.commit()
    ref = L0.copy()
    drift = 0.0
    if opt.leak_rate_hz > 0:
        drift = opt.leak_rate_hz * opt.contrast_threshold
        ref -= sim_events.leak_reference_offsets(rng_leak, c_pos)
    state = _pixel_state(L0, ref, c_pos, c_neg, renderer.rays, drift)
    buf = _EventBuffer(min(_INITIAL_EVENT_CAPACITY, 2 * batch_events))
    schedule = _Schedule(opt, renderer)
    times, disps, fails = [np.zeros(1)], [], 0
    base, t_before = 1, 0.0
    adaptive = skip is None
    skip = renderer.can_skip if adaptive else bool(skip) and renderer.can_skip
    dense_batches, rendered = 0, H * W
    batch = schedule.take(_FIRE_BATCH_SAMPLES)
    while len(batch["t"]):
        after = schedule.take(_FIRE_BATCH_SAMPLES)
        n, n_after = len(batch["t"]), len(after["t"])
        both = {k: np.concatenate([batch[k], after[k]]) for k in ("disp", "scale")}
        per_sample = max(_SKIP_SAFETY * float(np.max(both["scale"])) * float(np.max(
            both["disp"])), 1e-9)
        ts = np.r_[t_before, batch["t"]]
        due_cap = base + n + n_after - 1 if n_after else base + n - 1
        resume = np.array([base, 0, 0, buf.n, fails, 0, 0, base], np.int64)
        # the kernel runs a few samples at a time, so the spill's batches stay near
        # batch_events (the writing holds one of them with its ground truth)
        for m_end in range(base + _FIRE_CALL_SAMPLES, base + n + _FIRE_CALL_SAMPLES,
                           _FIRE_CALL_SAMPLES):
            m_end = min(m_end, base + n)
            start = buf.n
            while True:
                status = renderer.fire(batch["R"], batch["c"], ts, base, m_end, due_cap,
                                       per_sample, opt.max_sample_interval_s, state, buf,
                                       opt.refractory_us, opt.t0_us, resume, skip)
                buf.n = int(resume[3])
                if status == 1:
                    buf.grow()
                    continue
                if status < 0:
                    raise _no_ray(opt, float(ts[resume[0] - base + 1]))
                break
            buf.sort_sweep(start, W, H)
            t_done = float(ts[m_end - base])
            if buf.n >= batch_events and t_done < opt.duration_s:
                # later samples come after t_done: their events are no earlier than this (1 us
                # margin for the rounding of a crossing's time)
                spill.append(buf.t[:buf.n], buf.x[:buf.n], buf.y[:buf.n], buf.p[:buf.n],
                             opt.t0_us + int(math.floor(t_done * 1e6)) - 1)
                buf.n = 0
                resume[3] = 0
        fails = int(resume[4])
        rendered += int(resume[5])
        # skips cost a test per rendered pixel: where they leave most pixels rendered, render
        # densely for a while (and try again)
        if not adaptive:
            pass
        elif skip and resume[5] > _SKIP_MAX_RENDERED * n * H * W:
            skip, dense_batches = False, 0
        elif not skip and renderer.can_skip:
            dense_batches += 1
            skip = dense_batches >= _DENSE_BATCHES
        times.append(batch["t"])
        disps.append(batch["disp"])
        base, t_before = base + n, float(batch["t"][-1])
        if progress is not None:
            progress(t_before / opt.duration_s)
        batch = after
    spill.append(buf.t[:buf.n], buf.x[:buf.n], buf.y[:buf.n], buf.p[:buf.n], None)
    times = np.concatenate(times)
    return (times, np.concatenate(disps) if disps else np.zeros(0),
            _render_stats(rendered, len(times) * H * W, fails))


#: Per-pixel state of :func:`sim_render._fire_kernel` that a rendered pixel reads and writes,
#: packed into one record per pixel (:func:`_pixel_state`).
_PIXEL_RECORD = np.dtype([("L_last", "f8"), ("ref", "f8"), ("c_pos", "f8"), ("c_neg", "f8"),
                          ("reach", "f8"), ("anchor", "f8", (2,)), ("rays", "f8", (2,)),
                          ("retry", "i8"), ("last_us", "i8"), ("level", "i1")])


def _pixel_state(L0, ref, c_pos, c_neg, rays, drift: float) -> dict[str, Any]:
    """The ``state`` of :meth:`SceneRenderer.fire <pcaflow.datasets.sim.render.SceneRenderer.fire>`:
    the fields a rendered pixel uses (its last value, reference, thresholds, skip, refractory
    clock and ray) are views into one 97-byte record per pixel (:data:`_PIXEL_RECORD`), so a
    pixel rendered between sleeping ones touches two cache lines instead of one or more per
    array: at 1280x720 the state (~100 MB) is far beyond the caches and a sample renders ~20 %
    of the pixels, scattered along the edges (the fire kernel 10 % faster, docs/benchmarks.md).
    ``due`` and ``block_due``, which the sweep reads for every pixel of a block it visits, stay
    dense arrays of their own."""
    H, W = L0.shape
    rec = np.zeros((H, W), _PIXEL_RECORD)
    rec["L_last"], rec["ref"], rec["c_pos"], rec["c_neg"] = L0, ref, c_pos, c_neg
    rec["last_us"] = sim_events.NEVER_US
    rec["rays"] = rays
    state: dict[str, Any] = {k: rec[k] for k in _PIXEL_RECORD.names}
    state.update(due=np.ones((H, W), np.int64),
                 block_due=np.ones((H, -(-W // sim_render.FIRE_BLOCK_PX)), np.int64),
                 drift=drift)
    return state


def _render_stats(rendered: int, pixel_samples: int, fails: int) -> dict[str, Any]:
    """How a simulation rendered: ``pixels_rendered`` of ``pixel_samples`` (pixels x samples),
    ``skip_failures`` (skips whose premise did not hold at their end; 0 in every test)."""
    if fails:
        warnings.warn(f"the simulator skipped {fails} pixel renders whose premise (the texture "
                      f"under the pixel moves less than the bound) failed: events near them may "
                      f"be missing; please report the options", RuntimeWarning, stacklevel=3)
    return {"pixels_rendered": rendered, "pixel_samples": pixel_samples, "skip_failures": fails}


@dataclasses.dataclass(frozen=True, eq=False)
class GroundTruthChunk:
    """Consecutive events of a simulation (time-sorted) and their ground truth, one row per
    event, as :class:`SimulationResult` describes the fields."""

    events: EventArray
    source: np.ndarray
    flow_px_s: np.ndarray
    normal_flow_px_s: np.ndarray
    lifetime_s: np.ndarray
    flow_normalized_s: np.ndarray
    normal_flow_normalized_s: np.ndarray
    depth_m: np.ndarray
    surface: np.ndarray
    edge_distance_px: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of ``groundtruth_flow.npz`` (:data:`GROUNDTRUTH_FLOW_ARRAYS`, then
        :data:`GROUNDTRUTH_FLOW_EXTRA_ARRAYS`)."""
        ev = self.events
        return dict(t_us=ev.t, x=ev.x, y=ev.y, p=ev.p, flow_px_s=self.flow_px_s,
                    normal_flow_px_s=self.normal_flow_px_s, lifetime_s=self.lifetime_s,
                    is_noise=self.source != 0, flow_normalized_s=self.flow_normalized_s,
                    normal_flow_normalized_s=self.normal_flow_normalized_s,
                    depth_m=self.depth_m, source=self.source, surface=self.surface,
                    edge_distance_px=self.edge_distance_px,
                    near_edge=self.edge_distance_px <= NEAR_EDGE_PX)


class _Run:
    """One simulation as a stream: :meth:`chunks` renders (spilling the signal to a
    :class:`~pcaflow.datasets.sim.stream.SignalSpill`) and then yields time-ordered
    :class:`GroundTruthChunk` of at most ``chunk_events``; after it, the attributes hold the
    rest of what :class:`SimulationResult` has. The options are checked (scene, lens) on
    construction, before anything is written."""

    def __init__(self, opt: SimulatorOptions, chunk_events: int,
                 progress: Callable[[float], None] | None = None):
        if chunk_events < 1:
            raise ConfigError(f"chunk_events = {chunk_events}: expected >= 1")
        self.opt, self.chunk_events, self.progress = opt, chunk_events, progress
        self.rngs = _rngs(opt.seed)
        self.renderer, self.motion, self.scene_info = _scene(opt, self.rngs)
        self.camera = opt.camera()
        self.c_pos, self.c_neg = sim_events.pixel_thresholds(
            self.rngs["thresholds"], opt.height, opt.width, opt.contrast_threshold,
            opt.contrast_sigma, opt.contrast_min)
        self.hot_pixels = np.zeros(0, np.int64)
        self.counts = np.zeros(len(EVENT_SOURCES), np.int64)
        self.sample_times_s = self.sample_max_displacement_px = None
        self.render_stats: dict[str, Any] = {}

    def chunks(self, spill: sim_stream.SignalSpill) -> Iterator[GroundTruthChunk]:
        opt, rngs, progress = self.opt, self.rngs, self.progress
        fire = _fire_scene if isinstance(self.renderer, sim_render.SceneRenderer) else \
            _sample_and_fire
        self.sample_times_s, self.sample_max_displacement_px, self.render_stats = fire(
            opt, self.renderer, self.c_pos, self.c_neg, rngs["leak"],
            None if progress is None else (lambda f: progress(0.8 * f)), spill,
            self.chunk_events)
        H, W, T = opt.height, opt.width, opt.duration_s
        noise = sim_events.noise_events(rngs["noise"], H, W, opt.noise_rate_hz, T, opt.t0_us,
                                        opt.noise_on_fraction)
        self.hot_pixels = sim_events.hot_pixels(rngs["hot_pixels"], H, W, opt.hot_pixel_fraction)
        hot_ev = sim_events.hot_pixel_events(rngs["hot_pixels"], self.hot_pixels, W,
                                             opt.hot_pixel_rate_hz, T, opt.t0_us)
        total = max(spill.count + len(noise[0]) + len(hot_ev[0]), 1)
        done = 0
        for piece in sim_stream.merge_events(
                spill, noise, hot_ev, rngs["timing"], opt.timestamp_jitter_us,
                opt.timestamp_tick_us, opt.t0_us, opt.t0_us + int(round(T * 1e6))):
            for i in range(0, len(piece[0]), self.chunk_events):
                t, x, y, p, source = (a[i:i + self.chunk_events] for a in piece)
                yield self._groundtruth(EventArray(t, x, y, p, W, H), source)
                self.counts += np.bincount(source, minlength=len(EVENT_SOURCES))
                done += len(t)
                if progress is not None:
                    progress(0.8 + 0.2 * done / total)

    def _groundtruth(self, events: EventArray, source: np.ndarray) -> GroundTruthChunk:
        t_ev = (events.t - self.opt.t0_us) * 1e-6
        gt = self.renderer.groundtruth(events.x, events.y, t_ev)
        if gt is None:
            raise _no_ray(self.opt, float("nan"))
        if isinstance(self.renderer, sim_render.SceneRenderer):
            edge = self.renderer.edge_distance_px(events.x, events.y, t_ev)
            # an edge between two surfaces swept across the pixel between the samples around
            # a signal event: the event is the edge's, not the texture's (noise: never)
            ts = self.sample_times_s
            before, after = t_ev.copy(), t_ev.copy()
            if ts is not None and len(ts) > 1:
                sig = np.flatnonzero(source == 0)
                k = np.clip(np.searchsorted(ts, t_ev[sig], side="right") - 1, 0, len(ts) - 2)
                before[sig], after[sig] = ts[k], ts[k + 1]
            self.renderer.boundary_groundtruth(events.x, events.y, t_ev, before, after, gt)
        else:
            edge = np.full(len(events), np.inf, np.float32)
        flow, normal, lifetime = normal_flow_and_lifetime(gt["flow_px_s"], gt["grad_px"])
        flow_n, normal_n, _ = normal_flow_and_lifetime(gt["flow_normalized_s"],
                                                       gt["grad_normalized"])
        return GroundTruthChunk(events, source, flow, normal, lifetime, flow_n, normal_n,
                                gt["depth_m"], gt["surface"], edge)

    def sensor_info(self) -> dict[str, Any]:
        return _sensor_info(self.opt, self.c_pos, self.c_neg, self.hot_pixels, self.counts)

    def groundtruth(self) -> Trajectory:
        return _groundtruth(self.opt, self.motion)

    def imu(self) -> ImuSamples:
        return _imu(self.opt, self.motion, self.rngs["imu"])


def simulate(options: SimulatorOptions | None = None,
             progress: Callable[[float], None] | None = None) -> SimulationResult:
    """Simulate a sequence in memory; ``progress(fraction)`` (0..1) is called as it goes.
    (:func:`stream_simulation` writes one to disk in bounded memory.)"""
    opt = options or SimulatorOptions()
    run = _Run(opt, _INITIAL_EVENT_CAPACITY, progress)
    parts = list(run.chunks(sim_stream.SignalSpill()))
    if parts:
        cols = {f.name: np.concatenate([getattr(c, f.name) for c in parts])
                for f in dataclasses.fields(GroundTruthChunk) if f.name != "events"}
        events = EventArray.concatenate([c.events for c in parts], opt.width, opt.height)
    else:
        empty = run._groundtruth(EventArray.empty(opt.width, opt.height), np.zeros(0, np.int8))
        cols = {f.name: getattr(empty, f.name) for f in dataclasses.fields(GroundTruthChunk)
                if f.name != "events"}
        events = empty.events
    del parts
    edge = cols["edge_distance_px"]
    result = SimulationResult(
        events=events, camera=run.camera, groundtruth=run.groundtruth(), imu=run.imu(),
        is_noise=cols["source"] != 0, near_edge=edge <= NEAR_EDGE_PX, contrast_pos=run.c_pos,
        contrast_neg=run.c_neg, hot_pixels=run.hot_pixels, sensor_info=run.sensor_info(),
        options=opt, motion=run.motion, sample_times_s=run.sample_times_s,
        sample_max_displacement_px=run.sample_max_displacement_px, scene_info=run.scene_info,
        **cols)
    if progress is not None:
        progress(1.0)
    return result


def _sensor_info(opt: SimulatorOptions, c_pos, c_neg, hot, counts) -> dict[str, Any]:
    """The ``[sensor]`` table of ``simulation.toml``: lens, noise rates, hot pixels, and
    ``counts`` (events per :data:`EVENT_SOURCES` entry)."""
    W = opt.width
    return {
        "preset": opt.preset or "none",
        "sensor": f"{opt.width}x{opt.height}",
        "distortion": opt.distortion,
        "dist_coeffs": list(opt.dist_coeffs),
        "background_on_rate_hz": opt.noise_rate_hz * opt.noise_on_fraction,
        "background_off_rate_hz": opt.noise_rate_hz * (1.0 - opt.noise_on_fraction),
        "leak_rate_hz": opt.leak_rate_hz,
        "hot_pixel_count": int(len(hot)),
        "hot_pixel_rate_hz": opt.hot_pixel_rate_hz if len(hot) else 0.0,
        "hot_pixel_x": (hot % W).tolist(),
        "hot_pixel_y": (hot // W).tolist(),
        "contrast_threshold": opt.contrast_threshold,
        "contrast_sigma": opt.contrast_sigma,
        "contrast_pos_mean": float(c_pos.mean()), "contrast_pos_std": float(c_pos.std()),
        "contrast_neg_mean": float(c_neg.mean()), "contrast_neg_std": float(c_neg.std()),
        "refractory_us": opt.refractory_us,
        "timestamp_jitter_us": opt.timestamp_jitter_us,
        "timestamp_tick_us": opt.timestamp_tick_us,
        **{f"events_{name}": int(c) for name, c in zip(EVENT_SOURCES, counts)},
    }


def normal_flow_and_lifetime(flow_px_s: np.ndarray, grad: np.ndarray):
    """``(flow, normal flow, lifetime)`` from the motion field and the log-intensity gradient.

    Normal flow ``n = (g . u) g / |g|^2`` (px/s), lifetime ``1 / |n| = |g| / |g . u|`` (s): the
    time the edge needs to move one pixel along its normal. ``inf`` where ``g . u = 0``, NaN
    where ``g = 0``.
    """
    g2 = np.einsum("ni,ni->n", grad, grad)
    dot = np.einsum("ni,ni->n", grad, flow_px_s)
    with np.errstate(divide="ignore", invalid="ignore"):
        normal = (dot / g2)[:, None] * grad
        lifetime = np.sqrt(g2) / np.abs(dot)
    lifetime[g2 == 0] = np.nan
    normal[g2 == 0] = np.nan
    return flow_px_s, normal, lifetime


def _sample_times_us(opt: SimulatorOptions, rate_hz: float) -> np.ndarray:
    n = int(math.floor(opt.duration_s * rate_hz + 1e-9)) + 1
    return opt.t0_us + np.round(np.arange(n) * (1e6 / rate_hz)).astype(np.int64)


def _groundtruth(opt: SimulatorOptions, motion: sim_motion.CameraMotion) -> Trajectory:
    """``T_w_c`` at ``groundtruth_rate_hz`` from the analytic trajectory."""
    t_us = _sample_times_us(opt, opt.groundtruth_rate_hz)
    R, p = motion.pose_w((t_us - opt.t0_us) * 1e-6)
    T = np.zeros((len(t_us), 4, 4))
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, p, 1.0
    traj = Trajectory.from_matrices(t_us, T, info={"format": "simulated", "frame": "camera"})
    return traj.with_continuous_quaternions()


def _imu(opt: SimulatorOptions, motion: sim_motion.CameraMotion, rng) -> ImuSamples:
    """Gyro and accelerometer in the camera (= IMU) frame, with white noise and biases."""
    t_us = _sample_times_us(opt, opt.imu_rate_hz)
    t = (t_us - opt.t0_us) * 1e-6
    sq = math.sqrt(opt.imu_rate_hz)
    gyro = motion.angular_velocity_c(t) + np.asarray(opt.gyro_bias_rad_s) \
        + rng.normal(0.0, 1.0, (len(t), 3)) * (opt.gyro_noise_density * sq)
    accel = motion.specific_force_c(t) + np.asarray(opt.accel_bias_m_s2) \
        + rng.normal(0.0, 1.0, (len(t), 3)) * (opt.accel_noise_density * sq)
    return ImuSamples(t_us, gyro, accel, info={"format": "simulated", "frame": "camera"})


# -- options as TOML -------------------------------------------------------------------------
def options_to_toml(options: SimulatorOptions, sensor_info: dict[str, Any] | None = None,
                    scene_info: dict[str, Any] | None = None) -> str:
    """The options as a ``[simulator]`` TOML table (every field, defaults resolved), followed
    by the ``[sensor]`` description (:attr:`SimulationResult.sensor_info`) and the ``[scene]``
    description (:attr:`SimulationResult.scene_info`, see :func:`scene_table`) if given."""
    tables: dict[str, Any] = {"simulator": options}
    if sensor_info is not None:
        tables["sensor"] = sensor_info
    if scene_info is not None:
        tables["scene"] = scene_table(scene_info)
    return to_toml(tables, header="pcaflow simulator options (see "
                   "pcaflow.datasets.sim.simulator.SimulatorOptions); [sensor], [scene]: what "
                   "they produced")


def scene_table(scene_info: dict[str, Any]) -> dict[str, Any]:
    """``scene_info`` as a flat TOML table: the stripes' list of bands becomes one list per
    field (``band_name``, ``band_rows``, ...); the other scenes are flat already."""
    info = dict(scene_info)
    bands = info.pop("bands", None)
    if bands is not None:
        for key in bands[0] if bands else ():
            info[f"band_{key}"] = [list(b[key]) if isinstance(b[key], tuple) else b[key]
                                   for b in bands]
    return {k: list(v) if isinstance(v, tuple) else v for k, v in info.items()}


def load_scene_info(path: str | os.PathLike) -> dict[str, Any]:
    """The ``[scene]`` table of a ``simulation.toml`` (empty if it has none)."""
    return dict(load_toml(path).get("scene", {}))


def load_options(path: str | os.PathLike) -> SimulatorOptions:
    """Read a ``simulation.toml`` (the ``[simulator]`` table) back into options."""
    doc = load_toml(path)
    if "simulator" not in doc:
        raise ConfigError(f"{os.fspath(path)}: no [simulator] table")
    return apply_overrides({"simulator": SimulatorOptions()}, {"simulator": doc["simulator"]},
                           source=os.fspath(path))["simulator"]


def load_sensor_info(path: str | os.PathLike) -> dict[str, Any]:
    """The ``[sensor]`` table of a ``simulation.toml`` (empty if it has none)."""
    return dict(load_toml(path).get("sensor", {}))


# -- files -----------------------------------------------------------------------------------
def write_simulation(outdir: str | os.PathLike, result: SimulationResult,
                     progress: Callable[[float], None] | None = None) -> Path:
    """Write ``result`` as an Event Camera Dataset directory; returns its path.

    Files: ``events.txt``, ``calib.txt``, ``groundtruth.txt``, ``imu.txt`` (ECD layout,
    readable by :func:`pcaflow.datasets.open_sequence`); an equidistant lens, which calib.txt
    cannot hold, is written as a Kalibr ``camchain.yaml`` instead of ``calib.txt``;
    ``groundtruth_flow.npz`` (:data:`GROUNDTRUTH_FLOW_ARRAYS` and
    :data:`GROUNDTRUTH_FLOW_EXTRA_ARRAYS`, one row per event in ``events.txt`` order, see
    :func:`read_groundtruth_flow`); ``simulation.toml`` (the options, and the ``[sensor]``
    description: noise rates, hot pixels, threshold spread, event counts; the ``[scene]``
    description: textures, and the boxes and their faces' corners). The directory is
    written under a temporary name beside ``outdir`` and renamed when complete, so ``outdir``
    appears whole or not at all; an existing ``outdir`` must be empty or an earlier simulation
    (it has ``simulation.toml``), which is replaced whole. The files are those
    :func:`stream_simulation` writes for the same options.
    """
    r = result
    n = len(r.events)

    def chunks():
        step = DEFAULT_STREAM_CHUNK_EVENTS
        for i in range(0, n, step):
            sl = slice(i, i + step)
            yield GroundTruthChunk(r.events[sl], r.source[sl], r.flow_px_s[sl],
                                   r.normal_flow_px_s[sl], r.lifetime_s[sl],
                                   r.flow_normalized_s[sl], r.normal_flow_normalized_s[sl],
                                   r.depth_m[sl], r.surface[sl], r.edge_distance_px[sl])
            if progress is not None:
                progress(min(i + step, n) / max(n, 1))

    out = _write_directory(outdir, r.camera, chunks(), lambda: (
        r.groundtruth, r.imu, options_to_toml(r.options, r.sensor_info, r.scene_info)))
    if progress is not None:
        progress(1.0)
    return out


@dataclasses.dataclass(frozen=True)
class SimulationSummary:
    """What :func:`stream_simulation` wrote: the directory, the options, the event count, the
    camera, the ``[sensor]`` / ``[scene]`` descriptions of ``simulation.toml`` and how it was
    rendered (:func:`_render_stats`)."""

    path: Path
    options: SimulatorOptions
    n_events: int
    camera: CameraModel
    sensor_info: dict[str, Any]
    scene_info: dict[str, Any]
    render_stats: dict[str, Any]


def stream_simulation(outdir: str | os.PathLike, options: SimulatorOptions | None = None,
                      progress: Callable[[float], None] | None = None,
                      chunk_events: int = DEFAULT_STREAM_CHUNK_EVENTS) -> SimulationSummary:
    """Simulate and write a sequence to ``outdir`` in bounded memory (``pcaflow simulate``).

    The same files as :func:`write_simulation` of :func:`simulate`'s result, identical: the
    signal events are spilled to the temporary directory while rendering, then merged with
    the noise and written with their ground truth in time-ordered chunks of ``chunk_events``
    (``events.txt`` appended, each ground-truth array to its own ``.npy`` whose header gets
    the length at the end; the arrays are then stored into ``groundtruth_flow.npz``). Memory:
    the per-pixel state (~100 bytes a pixel), ``chunk_events`` events with their ground truth
    (~200 bytes each) and the background / hot-pixel events (kept whole: a few per cent of the
    events). ``progress(fraction)``: 0..0.8 while rendering, up to 1 as the events are written.
    """
    opt = options or SimulatorOptions()
    run = _Run(opt, int(chunk_events), progress)

    def chunks(tmp: Path):
        spill = sim_stream.SignalSpill(tmp / ".signal.spill")
        try:
            yield from run.chunks(spill)
        finally:
            spill.remove()

    out = _write_directory(outdir, run.camera, chunks, lambda: (
        run.groundtruth(), run.imu(), options_to_toml(opt, run.sensor_info(), run.scene_info)))
    if progress is not None:
        progress(1.0)
    return SimulationSummary(out, opt, int(run.counts.sum()), run.camera, run.sensor_info(),
                             run.scene_info, run.render_stats)


def _write_directory(outdir, camera: CameraModel, chunks, finish) -> Path:
    """The simulation directory, atomically. ``chunks``: :class:`GroundTruthChunk` in time
    order (or a function of the temporary directory returning them); ``finish()``, called
    after the last chunk: ``(groundtruth trajectory, IMU samples, simulation.toml text)``."""
    from pcaflow.datasets.formats.ecd import format_events_txt
    from pcaflow.datasets.formats.imu_io import write_ecd_imu
    from pcaflow.datasets.formats.trajectory_io import write_ecd_groundtruth

    out = Path(outdir)
    with atomic_dir(out, marker="simulation.toml") as tmp:
        if camera.distortion == "equidistant":
            with atomic_open(tmp / "camchain.yaml", "w", encoding="utf-8", newline="\n") as f:
                f.write(kalibr_camchain_yaml(camera))
        else:
            write_ecd_calib(tmp / "calib.txt", camera)
        columns: dict[str, sim_stream.NpyAppender] = {}
        with open(tmp / "events.txt", "wb") as f:
            for chunk in (chunks(tmp) if callable(chunks) else chunks):
                f.write(format_events_txt(chunk.events))
                for name, a in chunk.arrays().items():
                    if name not in columns:
                        columns[name] = sim_stream.NpyAppender(tmp / f".gt.{name}.npy", a.dtype,
                                                               a.shape[1:])
                    columns[name].append(a)
        groundtruth, imu, toml_text = finish()
        if not columns:   # no events: empty arrays of the right types
            columns = _empty_columns(tmp)
        for c in columns.values():
            c.close()
        sim_stream.pack_npz(tmp / "groundtruth_flow.npz",
                            {name: c.path for name, c in columns.items()})
        for c in columns.values():
            c.path.unlink()
        write_ecd_groundtruth(tmp / "groundtruth.txt", groundtruth)
        write_ecd_imu(tmp / "imu.txt", imu)
        with atomic_open(tmp / "simulation.toml", "w", encoding="utf-8", newline="\n") as f:
            f.write(toml_text)
    return out


#: Types of the ``groundtruth_flow.npz`` arrays: (dtype, shape of a row).
_GROUNDTRUTH_FLOW_TYPES = {
    "t_us": ("<i8", ()), "x": ("<u2", ()), "y": ("<u2", ()), "p": ("i1", ()),
    "flow_px_s": ("<f8", (2,)), "normal_flow_px_s": ("<f8", (2,)), "lifetime_s": ("<f8", ()),
    "is_noise": ("?", ()), "flow_normalized_s": ("<f8", (2,)),
    "normal_flow_normalized_s": ("<f8", (2,)), "depth_m": ("<f8", ()), "source": ("i1", ()),
    "surface": ("<i2", ()), "edge_distance_px": ("<f4", ()), "near_edge": ("?", ()),
}


def _empty_columns(tmp: Path) -> dict[str, sim_stream.NpyAppender]:
    return {name: sim_stream.NpyAppender(tmp / f".gt.{name}.npy", dtype, shape)
            for name, (dtype, shape) in _GROUNDTRUTH_FLOW_TYPES.items()}


def kalibr_camchain_yaml(camera: CameraModel) -> str:
    """``camera`` as a one-camera Kalibr camchain (``cam0``, pinhole projection), the text
    :func:`pcaflow.calib.load_kalibr_camchain` reads back."""
    model = {"none": "none", "radtan": "radtan", "equidistant": "equidistant"}[camera.distortion]
    if camera.distortion == "radtan" and (len(camera.dist_coeffs) != 4 and any(camera.dist_coeffs[4:])):
        raise ConfigError("a Kalibr radtan camchain holds k1 k2 p1 p2 only")
    coeffs = list(camera.dist_coeffs[:4]) if camera.distortion == "radtan" else list(camera.dist_coeffs)
    fmt = lambda vals: "[" + ", ".join(repr(float(v)) for v in vals) + "]"  # noqa: E731
    return (f"cam0:\n  camera_model: pinhole\n"
            f"  intrinsics: {fmt((camera.fx, camera.fy, camera.cx, camera.cy))}\n"
            f"  distortion_model: {model}\n  distortion_coeffs: {fmt(coeffs)}\n"
            f"  resolution: [{camera.width}, {camera.height}]\n")


def read_groundtruth_flow(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read ``groundtruth_flow.npz`` (or the directory holding it); checks names and lengths.

    Returns :data:`GROUNDTRUTH_FLOW_ARRAYS`, plus those of :data:`GROUNDTRUTH_FLOW_EXTRA_ARRAYS`
    the file has.
    """
    p = Path(path)
    if p.is_dir():
        p = p / "groundtruth_flow.npz"
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = [k for k in GROUNDTRUTH_FLOW_ARRAYS if k not in z.files]
            if missing:
                raise EventFileError(p, f"missing array {missing[0]!r} (expected "
                                     f"{', '.join(GROUNDTRUTH_FLOW_ARRAYS)})")
            data = {k: z[k] for k in GROUNDTRUTH_FLOW_ARRAYS + GROUNDTRUTH_FLOW_EXTRA_ARRAYS
                    if k in z.files}
    except (OSError, ValueError) as exc:
        raise EventFileError(p, f"not a readable .npz file ({exc})") from None
    n = len(data["t_us"])
    shapes = {"flow_px_s": (n, 2), "normal_flow_px_s": (n, 2), "flow_normalized_s": (n, 2),
              "normal_flow_normalized_s": (n, 2)}
    for k, a in data.items():
        want = shapes.get(k, (n,))
        if a.shape != want:
            raise EventFileError(p, f"array {k!r} has shape {a.shape}, expected {want}",
                                 position=f"array {k}")
    return data


def run_simulation(outdir: str | os.PathLike, scene: str = "checkerboard", motion: str = "6dof",
                   duration_s: float = 2.0, seed: int = 0,
                   progress: Callable[[float], None] | None = None, preset: str = "",
                   **options) -> SimulationResult:
    """Simulate a sequence in memory and write it to ``outdir``; returns it all
    (:func:`stream_simulation`, what ``pcaflow simulate`` runs, writes the same files in
    bounded memory and returns a :class:`SimulationSummary`).

    ``preset``: a :data:`SENSOR_PRESETS` name (``""``: the defaults); ``options``: any other
    :class:`SimulatorOptions` field, replacing the preset's value (unknown names raise
    ConfigError). ``progress(fraction)``: 0..0.8 while simulating, up to 1 when the files are
    written.
    """
    opt = preset_options(preset, scene=scene, motion=motion, duration_s=duration_s, seed=seed,
                         **options)
    result = simulate(opt, None if progress is None else (lambda f: progress(0.8 * f)))
    write_simulation(outdir, result,
                     None if progress is None else (lambda f: progress(0.8 + 0.2 * f)))
    return result
