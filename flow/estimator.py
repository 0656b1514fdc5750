"""Per-event flow estimators: the streaming estimator base, the PCA estimators and a registry
of methods (streaming a sequence through one: :func:`pcaflow.flow.run.run_flow`).

Every estimator is streaming: :meth:`FlowEstimator.process` takes consecutive chunks of one
stream and carries its state (bounded by the sensor size) between calls, so that any chunking
gives the same result as one chunk.

:data:`METHODS` is the one registry of flow methods: name -> estimator class, in the paper's
order. Its names are known without importing anything; the baselines' classes ("lk",
"plane", "plane-sg") register themselves when their modules (``pcaflow.flow.lucas_kanade``,
``pcaflow.flow.plane_fit``) are imported, which looking one up does. An estimator's options are
the keyword arguments of its constructor after ``(width, height)``, each an options dataclass
or None (its defaults): :func:`option_components` reads them from the signature, and
:func:`default_options` gives their defaults without building an estimator.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import typing
from collections.abc import Iterator, Mapping

import numpy as np

from pcaflow._jit import njit
from pcaflow.datasets.events import EventArray
from pcaflow.errors import ConfigError
from pcaflow.flow.filters import NEVER, EventFilter, check_events
from pcaflow.flow.options import (ActivityOptions, LevelsOptions, PcaFlowOptions,
                                  RefractoryOptions, WeightedOptions)
from pcaflow.flow.pca import PAD, pca_flow_kernel, pca_params, planarity_window
from pcaflow.flow.regularize import levels_flow_kernel, weighted_flow_kernel, weighted_params
from pcaflow.flow.result import FlowResult, Reason


class FlowEstimator:
    """Base of every per-event flow method.

    Subclasses set :attr:`method`, call ``super().__init__(width, height)`` (which resets only
    the base state) and then ``self.reset()``, implement :meth:`_process` (events already
    checked by :meth:`process`) and :meth:`reset` (which must call ``super().reset()``), and may
    use :meth:`_result` to wrap kernel outputs. Register with :func:`register`.
    """

    method: str = ""

    def __init__(self, width: int, height: int):
        if not (0 < int(width) <= 65535 and 0 < int(height) <= 65535):
            raise ConfigError(f"sensor size {width}x{height} is invalid")
        self.width = int(width)
        self.height = int(height)
        FlowEstimator.reset(self)

    def reset(self) -> None:
        """Forget the stream (state back to "no event yet")."""
        self.n_seen = 0
        self.t_last = np.iinfo(np.int64).min

    def options(self) -> dict:
        """The option dataclasses of this estimator, by component name (for printing/saving)."""
        return {}

    def process(self, events: EventArray) -> FlowResult:
        """Flow of the next chunk of the stream, one row per event in input order.

        :raises ConfigError: sensor size differs. :raises EventFileError: ``event #i`` (stream
        index) out of time order (also across chunks), off the sensor or with bad polarity.
        """
        check_events(events, self.width, self.height, self.t_last, self.n_seen)
        result = self._process(events)
        if len(events):
            self.t_last = int(events.t[-1])
        self.n_seen += len(events)
        return result

    def _process(self, events: EventArray) -> FlowResult:
        raise NotImplementedError

    @staticmethod
    def _result(vx: np.ndarray, vy: np.ndarray, lifetime_s: np.ndarray,
                reason: np.ndarray, t_ref_us: np.ndarray | None = None) -> FlowResult:
        return FlowResult(vx, vy, lifetime_s, reason == Reason.OK, reason, t_ref_us=t_ref_us)


def _option(value, cls, name: str):
    """``value`` (default ``cls()``) validated; ConfigError if it is not a ``cls``."""
    if value is None:
        value = cls()
    if not isinstance(value, cls):
        raise ConfigError(f"option {name} must be a {cls.__name__}, got {type(value).__name__}")
    return value.validate()


class _PcaBase(FlowEstimator):
    """Shared state of the PCA variants: the event filter and the surface of active events."""

    def __init__(self, width: int, height: int, pca: PcaFlowOptions | None = None,
                 refractory: RefractoryOptions | None = None,
                 activity: ActivityOptions | None = None):
        self.pca = _option(pca, PcaFlowOptions, "pca")
        self.filter = EventFilter(width, height, refractory, activity)
        self._prm = pca_params(self.pca)
        super().__init__(width, height)
        self.reset()

    def reset(self) -> None:
        super().reset()
        self.filter.reset()
        self.surface = np.full((2, self.height + 2 * PAD, self.width + 2 * PAD), NEVER,
                               dtype=np.int64)
        #: µs, time of every accepted event per polarity and pixel (the surface keeps a
        #: passage's first: ``PcaFlowOptions.surface_refresh_us``)
        self.fire = np.full_like(self.surface, NEVER)
        #: the adaptive planarity limit's window per neighbourhood size (flow/pca.py)
        self.planarity_ring, self.planarity_hist, self.planarity_meta = planarity_window(
            self.pca, self._planarity_levels())

    def _planarity_levels(self) -> int:
        """Neighbourhood sizes that fit a plane per event (each has its planarity window)."""
        return 1

    def _planarity_state(self) -> tuple:
        return self.planarity_ring, self.planarity_hist, self.planarity_meta

    def options(self) -> dict:
        return {"pca": self.pca, "refractory": self.filter.refractory,
                "activity": self.filter.activity}

    def _outputs(self, n: int):
        """Kernel outputs ``vx``, ``vy`` px/s, ``lifetime`` s, ``reason``, ``t_ref`` µs."""
        return (np.empty(n, np.float64), np.empty(n, np.float64), np.empty(n, np.float64),
                np.empty(n, np.uint8), np.empty(n, np.int64))

    def _common_args(self, events: EventArray) -> tuple:
        f = self.filter
        return events.t, events.x, events.y, events.p, f.state, f.params, self.surface, self.fire


class PcaFlow(_PcaBase):
    """PCA flow with filtering, no regularization (§4.1-4.2, Algorithm 1)."""

    method = "pca"

    def _process(self, events: EventArray) -> FlowResult:
        vx, vy, life, reason, t_ref = self._outputs(len(events))
        planarity = np.empty(len(events), np.float64)
        pca_flow_kernel(*self._common_args(events), self.pca.neighbourhood // 2, self._prm,
                        self._planarity_state(), vx, vy, life, reason, t_ref, planarity)
        self.filter.n_seen += len(events)
        return dataclasses.replace(self._result(vx, vy, life, reason, t_ref), planarity=planarity)


class PcaWeightedFlow(_PcaBase):
    """PCA flow regularized by the inverse-time weighted "active flow" (§4.3, eq. (13))."""

    method = "pca-weighted"

    def __init__(self, width: int, height: int, pca: PcaFlowOptions | None = None,
                 refractory: RefractoryOptions | None = None,
                 activity: ActivityOptions | None = None,
                 weighted: WeightedOptions | None = None):
        self.weighted = _option(weighted, WeightedOptions, "weighted")
        self._wprm = weighted_params(self.weighted)
        super().__init__(width, height, pca, refractory, activity)

    def reset(self) -> None:
        super().reset()
        shape = self.surface.shape
        self.flow_vx = np.zeros(shape, np.float64)
        self.flow_vy = np.zeros(shape, np.float64)
        self.flow_t = np.full(shape, NEVER, dtype=np.int64)
        #: µs, reference (centroid) time of each stored raw PCA flow
        self.flow_tref = np.full(shape, NEVER, dtype=np.int64)

    def options(self) -> dict:
        return {**super().options(), "weighted": self.weighted}

    def _process(self, events: EventArray) -> FlowResult:
        vx, vy, life, reason, t_ref = self._outputs(len(events))
        weighted_flow_kernel(*self._common_args(events), self.pca.neighbourhood // 2, self._prm,
                             self._planarity_state(),
                             (self.flow_vx, self.flow_vy, self.flow_t, self.flow_tref),
                             self._wprm, vx, vy, life, reason, t_ref)
        self.filter.n_seen += len(events)
        return self._result(vx, vy, life, reason, t_ref)


class PcaLevelsFlow(_PcaBase):
    """PCA flow averaged over several neighbourhood sizes (§4.3, Algorithm 2). The
    ``pca.neighbourhood`` option is not used (the sizes are ``levels.sizes``)."""

    method = "pca-levels"

    def __init__(self, width: int, height: int, pca: PcaFlowOptions | None = None,
                 refractory: RefractoryOptions | None = None,
                 activity: ActivityOptions | None = None,
                 levels: LevelsOptions | None = None):
        self.levels = _option(levels, LevelsOptions, "levels")
        self._sizes = np.array(sorted(self.levels.sizes), dtype=np.int64)
        if len(set(self.levels.sizes)) != len(self.levels.sizes):
            raise ConfigError(f"option levels.sizes={self.levels.sizes!r} is invalid: "
                              f"expected distinct sizes")
        super().__init__(width, height, pca, refractory, activity)

    def options(self) -> dict:
        return {**super().options(), "levels": self.levels}

    def _planarity_levels(self) -> int:
        return len(self._sizes)

    def _process(self, events: EventArray) -> FlowResult:
        vx, vy, life, reason, t_ref = self._outputs(len(events))
        levels_flow_kernel(*self._common_args(events), self._sizes, len(self._sizes) // 2,
                           self.levels.required_levels(), self._prm, self._planarity_state(),
                           vx, vy, life, reason, t_ref)
        self.filter.n_seen += len(events)
        return self._result(vx, vy, life, reason, t_ref)

class MethodRegistry(Mapping):
    """Flow methods by name -> estimator class (``(width, height, **options)``), in order.

    Iterating, ``len`` and ``in`` use the names only; looking a name up imports the module
    that defines its estimator the first time (the numba kernels of a baseline are loaded
    only when that baseline is used).
    """

    def __init__(self, modules: dict[str, str]):
        self._modules = dict(modules)
        self._classes: dict[str, type[FlowEstimator]] = {}

    def __getitem__(self, name: str) -> type[FlowEstimator]:
        if name not in self._classes and name in self._modules:
            importlib.import_module(self._modules[name])
        return self._classes[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._modules)

    def __len__(self) -> int:
        return len(self._modules)

    def __contains__(self, name: object) -> bool:
        return name in self._modules

    def register(self, cls: type[FlowEstimator]) -> type[FlowEstimator]:
        if not cls.method:
            raise ValueError(f"{cls.__name__} has no method name")
        self._modules.setdefault(cls.method, cls.__module__)
        self._classes[cls.method] = cls
        return cls


#: Every flow method: the paper's (``pca`` and its two regularizations) and its baselines.
METHODS = MethodRegistry({
    "pca": __name__, "pca-weighted": __name__, "pca-levels": __name__,
    "plane": "pcaflow.flow.plane_fit", "plane-sg": "pcaflow.flow.plane_fit",
    "lk": "pcaflow.flow.lucas_kanade"})
for _cls in (PcaFlow, PcaWeightedFlow, PcaLevelsFlow):
    METHODS.register(_cls)


def register(cls: type[FlowEstimator]) -> type[FlowEstimator]:
    """Add ``cls`` to :data:`METHODS` under ``cls.method`` (usable as a class decorator)."""
    return METHODS.register(cls)


def _known_method(method: str) -> None:
    if method not in METHODS:
        raise ConfigError(f"unknown flow method {method!r}: expected one of {', '.join(METHODS)}")


def option_components(method: str) -> dict[str, type]:
    """The options of ``method``: component name -> options dataclass, in the order of the
    estimator's constructor (and of :meth:`FlowEstimator.options`)."""
    _known_method(method)
    init = METHODS[method].__init__
    hints = typing.get_type_hints(init)
    names = list(inspect.signature(init).parameters)[3:]         # after self, width, height
    out = {}
    for name in names:
        kinds = [t for t in typing.get_args(hints[name]) if t is not type(None)] or [hints[name]]
        out[name] = kinds[0]
    return out


def default_options(method: str) -> dict:
    """The option dataclasses of ``method`` with their defaults, by component name (the values
    an estimator built without options holds)."""
    return {name: cls().validate() for name, cls in option_components(method).items()}


def make_estimator(method: str, width: int, height: int, **options) -> FlowEstimator:
    """A new estimator of ``method`` for a ``width x height`` sensor; ``options`` are the
    method's option dataclasses by keyword (e.g. ``pca=PcaFlowOptions(neighbourhood=9)``)."""
    _known_method(method)
    try:
        return METHODS[method](width, height, **options)
    except TypeError as exc:
        raise ConfigError(f"bad options for flow method {method!r}: {exc}") from None


def with_normalized_flow(result: FlowResult, events: EventArray, camera) -> FlowResult:
    """``result`` with ``vx_n``, ``vy_n`` (1/s): the normal flow of each valid event in
    normalized camera coordinates (NaN where not valid, or where the distortion model cannot be
    inverted).

    A normal flow ``v = s n`` (pixels) says only that the full flow ``u`` satisfies
    ``n . u = s``. With ``J = d(normalized)/d(pixel)`` at the event's pixel
    (``camera.flow_jacobian_lut``) and ``u_n = J u``, that is ``(J^-T n) . u_n = s``: the
    normal in normalized coordinates is ``m = J^-T n`` (an edge's normal does not map like a
    vector through an anisotropic ``J``) and the normal speed ``s / |m|``, so
    ``v_n = |v|^2 w / |w|^2`` with ``w = J^-T v``. For an isotropic ``J`` (a pinhole with
    ``fx = fy``) this is ``J v``; through a lens it is not. A full flow (LK where both
    eigenvalues pass) gives the same constraint on ``u_n``. One compiled pass over the rows
    (:func:`_normalized_flow_rows`; :func:`normalized_normal_flow` is the same arithmetic on
    arrays, and the tests hold the two equal).
    """
    n = len(result)
    vx_n = np.empty(n)
    vy_n = np.empty(n)
    if n:
        x, y = np.asarray(events.x), np.asarray(events.y)
        if not (np.issubdtype(x.dtype, np.integer) and np.issubdtype(y.dtype, np.integer)):
            raise ValueError(f"x and y must be integer pixel indices, got {x.dtype} and {y.dtype}")
        bad = _normalized_flow_rows(np.asarray(result.vx, np.float64),
                                    np.asarray(result.vy, np.float64), result.valid, x, y,
                                    camera.flow_jacobian_lut(), vx_n, vy_n)
        if bad >= 0:
            raise ValueError(f"event off the {camera.width}x{camera.height} sensor at index "
                             f"{bad}: x={int(x[bad])}, y={int(y[bad])}")
    return dataclasses.replace(result, vx_n=vx_n, vy_n=vy_n)


@njit
def _normalized_flow_rows(vx, vy, valid, x, y, jac, out_x, out_y):
    """:func:`with_normalized_flow`'s rows: ``out_x``, ``out_y`` = the normalized normal flow
    of each valid row through ``jac[y, x]`` (H, W, 2, 2), NaN elsewhere (the arithmetic of
    :func:`normalized_normal_flow`). Returns the first valid row whose pixel is off the
    table, -1 if none (the rows from it on are not written)."""
    H, W = jac.shape[0], jac.shape[1]
    nan = np.nan
    for i in range(vx.shape[0]):
        if not valid[i]:
            out_x[i] = nan
            out_y[i] = nan
            continue
        xi = np.int64(x[i])
        yi = np.int64(y[i])
        if xi < 0 or yi < 0 or xi >= W or yi >= H:
            return i
        j00, j01 = jac[yi, xi, 0, 0], jac[yi, xi, 0, 1]
        j10, j11 = jac[yi, xi, 1, 0], jac[yi, xi, 1, 1]
        a, b = vx[i], vy[i]
        det = j00 * j11 - j01 * j10
        wx = (j11 * a - j10 * b) / det
        wy = (j00 * b - j01 * a) / det
        g = (a * a + b * b) / (wx * wx + wy * wy)
        out_x[i] = g * wx
        out_y[i] = g * wy
    return -1


def normalized_normal_flow(vx: np.ndarray, vy: np.ndarray, jac: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Normal flow ``(vx, vy)`` (px/s, N) in normalized coordinates (1/s) through the flow
    Jacobians ``jac`` (N, 2, 2, ``d(normalized)/d(pixel)``): ``|v|^2 w / |w|^2`` with
    ``w = J^-T v`` (see :func:`with_normalized_flow`); NaN where ``J`` is singular or NaN."""
    det = jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        wx = (jac[:, 1, 1] * vx - jac[:, 1, 0] * vy) / det
        wy = (jac[:, 0, 0] * vy - jac[:, 0, 1] * vx) / det
        g = (vx * vx + vy * vy) / (wx * wx + wy * wy)
    return g * wx, g * wy
