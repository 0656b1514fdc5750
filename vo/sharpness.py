"""Sharpness of event images, and the lifetime-versus-fixed-window comparison.

Both measures are computed on the *event-normalized* image ``J = I * (H W) / n`` of an event
image ``I`` (``H x W`` pixels) with ``n`` events drawn, smoothed (below): for a count image the
mean of ``J`` is 1 (when no bilinear tap fell off the sensor), so the measures do not grow with
the number of events drawn, only with how concentrated they are. An image with no event drawn
has no sharpness (NaN).

* variance ``var(J) = (1 / HW) sum_p (J(p) - mean J)^2``: the contrast-maximization objective
  (Gallego, Rebecq, Scaramuzza, "A unifying contrast maximization framework for event cameras",
  CVPR 2018). For a count image whose events fill ``L`` pixels evenly it is
  ``HW / L - 1``: the inverse of the fraction of the sensor they cover.
* gradient energy ``(1 / HW) sum_p |grad J(p)|^2`` (Gallego, Gehrig, Scaramuzza, "Focus is all
  you need: loss functions for event-based vision", CVPR 2019, "gradient magnitude"). Gradients:
  ``"sobel"`` (default) the 3x3 Sobel operator divided by 8 (so a unit ramp has gradient 1) on
  the ``(H-2) x (W-2)`` interior; ``"forward"`` forward differences ``J[y, x+1] - J[y, x]`` and
  ``J[y+1, x] - J[y, x]`` where both pixels exist. The sum is always divided by ``H W``.

Smoothing: :func:`sharpness` and :func:`compare_sharpness` first convolve ``J`` with a Gaussian
of ``smooth_px`` (default 1 px; zero outside the sensor, truncated at 4 sigma), as contrast
maximization does with its image of warped events (Gallego et al. 2018 replace the Dirac delta of
each event by a Gaussian of about 1 px). Without it a sparse image says nothing about
structure: if no pixel holds more than one event the variance of a count image is exactly
``HW / n - 1`` whatever the events' arrangement. That is nearly always the case for PCA-flow
lifetime images of the Event Camera Dataset: after the refractory filter the boxes_rotation
window's 1,482 valid events (5.5 ms) fall on 1,481 distinct pixels.

Caveat of per-event normalization (documented, not corrected): pixel counts are sampled, so with
few events per covered pixel the variance has a positive bias of about ``HW / n`` (Poisson shot
noise of a count image, less after smoothing). Images with fewer events therefore look sharper.
:func:`compare_sharpness` reports, besides fixed windows, a *count-matched* window with exactly
as many events as the lifetime image, which has the same bias and isolates the effect of which
events are drawn.

Splat: :func:`compare_sharpness` draws with ``splat="nearest"`` unless told otherwise. Unwarped
events sit on pixel centres, where a bilinear splat is a nearest one, but warped events land
between centres and a bilinear splat spreads each over four pixels, which lowers the variance
whatever the flow: simulated 6-DoF checkerboard, 10 ms window of valid PCA events, with the
simulator's exact full flow, variance unwarped 4.70, warped bilinear 4.56, warped nearest 4.96
(1 px smoothing). Only the nearest splat compares warped with unwarped images fairly.

Pure numpy / scipy: no I/O.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.ndimage import gaussian_filter

from pcaflow.datasets.events import EventArray
from pcaflow.errors import ConfigError
from pcaflow.vo.event_image import (EventImage, EventImageOptions, event_images,
                                    last_events_image)

GRADIENTS = ("sobel", "forward")

#: The images :func:`compare_sharpness` measures, in report order.
COMPARED = ("lifetime", "lifetime_warped", "window", "window_valid", "window_warped",
            "count_matched")


def normalized(image: np.ndarray, n_events: int) -> np.ndarray:
    """``image * (H W) / n_events`` as float64 (a new array); all NaN if ``n_events`` is 0."""
    img = np.asarray(image, np.float64)
    if img.ndim != 2:
        raise ConfigError(f"expected a 2-D image, got shape {img.shape}")
    if n_events <= 0:
        return np.full(img.shape, np.nan)
    return img * (img.size / float(n_events))


def image_variance(image: np.ndarray) -> float:
    """Population variance of all pixels (image units squared); NaN for an empty image."""
    img = np.asarray(image, np.float64)
    return float(img.var()) if img.size else float("nan")


def _gradients(img: np.ndarray, method: str) -> tuple[np.ndarray, np.ndarray]:
    if method == "forward":
        return img[:, 1:] - img[:, :-1], img[1:, :] - img[:-1, :]
    if method == "sobel":
        a = img
        gx = ((a[:-2, 2:] - a[:-2, :-2]) + 2.0 * (a[1:-1, 2:] - a[1:-1, :-2])
              + (a[2:, 2:] - a[2:, :-2])) / 8.0
        gy = ((a[2:, :-2] - a[:-2, :-2]) + 2.0 * (a[2:, 1:-1] - a[:-2, 1:-1])
              + (a[2:, 2:] - a[:-2, 2:])) / 8.0
        return gx, gy
    raise ConfigError(f"gradient {method!r} is invalid: expected one of "
                      f"{', '.join(map(repr, GRADIENTS))}")


def gradient_energy(image: np.ndarray, method: str = "sobel") -> float:
    """``(1 / HW) sum |grad image|^2`` (image units squared per px^2) with ``"sobel"`` or
    ``"forward"`` gradients (module docstring); NaN for an empty image."""
    img = np.asarray(image, np.float64)
    if img.ndim != 2:
        raise ConfigError(f"expected a 2-D image, got shape {img.shape}")
    gx, gy = _gradients(img, method)
    if not img.size:
        return float("nan")
    return float((np.sum(gx * gx) + np.sum(gy * gy)) / img.size)


def smoothed(image: np.ndarray, smooth_px: float) -> np.ndarray:
    """``image`` (float64 copy) convolved with a Gaussian of standard deviation ``smooth_px``
    (px; 0: unchanged), zero outside the image, truncated at 4 standard deviations."""
    if isinstance(smooth_px, bool) or not (isinstance(smooth_px, (int, float))
                                           and math.isfinite(smooth_px) and smooth_px >= 0):
        raise ConfigError(f"smooth_px={smooth_px!r} is invalid: expected a number of pixels >= 0")
    img = np.array(image, np.float64)
    if smooth_px == 0 or not np.all(np.isfinite(img)):
        return img
    return gaussian_filter(img, float(smooth_px), mode="constant", cval=0.0, truncate=4.0)


def sharpness(image: EventImage, gradient: str = "sobel", smooth_px: float = 1.0) -> dict:
    """``{"n_events", "variance", "gradient_energy"}`` of the event-normalized image smoothed
    by a Gaussian of ``smooth_px`` (module docstring); NaN measures when no event was drawn."""
    j = smoothed(normalized(image.image, image.n_drawn), smooth_px)
    return {"n_events": image.n_drawn, "variance": image_variance(j),
            "gradient_energy": gradient_energy(j, gradient)}


def compare_sharpness(events: EventArray, vx, vy, lifetime_s, valid, query_times_us,
                      window_us: int, *, options: EventImageOptions | None = None,
                      gradient: str = "sobel", smooth_px: float = 1.0) -> dict:
    """Sharpness of lifetime images against fixed-window images at each query time (µs).

    ``vx``, ``vy`` (px/s), ``lifetime_s`` (s), ``valid``: per-event flow of ``events`` (columns of
    a :class:`pcaflow.flow.result.FlowResult`). ``options`` gives ``variant``, ``splat`` and
    ``max_lifetime_s`` (default: :class:`EventImageOptions` with ``splat="nearest"``, see the
    module notes); the rest is set per image:

    * ``lifetime``, ``lifetime_warped``: lifetime mode, without / with warping;
    * ``window``: all events with ``T - window_us <= t_i <= T``, not warped (plain accumulation);
    * ``window_valid``: the same window, only events with valid flow (the lifetime images'
      population), not warped;
    * ``window_warped``: the same window, valid events warped to ``T``;
    * ``count_matched``: the most recent valid events up to ``T``, as many as the ``lifetime``
      image drew, not warped.

    Returns ``{"query_times_us": int64 (K,), "window_us", "gradient", "smooth_px",
    "normalization", "options": dict, "images": {name: {"n_events": int64 (K,), "variance":
    float64 (K,), "gradient_energy": float64 (K,)}}}``, the measures of :func:`sharpness` (with
    ``gradient`` and ``smooth_px``) per query time.
    """
    base = (options if options is not None else EventImageOptions(splat="nearest")).validate()
    if gradient not in GRADIENTS:
        raise ConfigError(f"gradient {gradient!r} is invalid: expected one of "
                          f"{', '.join(map(repr, GRADIENTS))}")
    smoothed(np.zeros((1, 1)), smooth_px)                # validates smooth_px
    base = dataclasses.replace(base, window_us=window_us).validate()
    times = list(query_times_us)
    flow = (vx, vy, lifetime_s, valid)
    configs = {
        "lifetime": dict(mode="lifetime", warp=False),
        "lifetime_warped": dict(mode="lifetime", warp=True),
        "window": dict(mode="window", warp=False, require_flow=False),
        "window_valid": dict(mode="window", warp=False, require_flow=True),
        "window_warped": dict(mode="window", warp=True),
    }
    drawn = {name: event_images(events, *flow, times, dataclasses.replace(base, **cfg))
             for name, cfg in configs.items()}
    times = [im.t_us for im in drawn["lifetime"]]        # validated by event_images
    unwarped = dataclasses.replace(base, warp=False)
    drawn["count_matched"] = [last_events_image(events, *flow, t, im.n_drawn, unwarped)
                              for t, im in zip(times, drawn["lifetime"])]
    images = {}
    for name in COMPARED:
        rows = [sharpness(im, gradient, smooth_px) for im in drawn[name]]
        images[name] = {
            "n_events": np.array([r["n_events"] for r in rows], np.int64),
            "variance": np.array([r["variance"] for r in rows], np.float64),
            "gradient_energy": np.array([r["gradient_energy"] for r in rows], np.float64)}
    return {"query_times_us": np.array(times, np.int64), "window_us": int(window_us),
            "gradient": gradient, "smooth_px": float(smooth_px),
            "normalization": "image * (height * width) / events drawn",
            "options": dataclasses.asdict(base), "images": images}
