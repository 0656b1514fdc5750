"""``pcaflow batch``: a grid of jobs (sequences x configurations x tasks) on Ray, resumable,
with an aggregate report.

A spec is a TOML file (paths in it are relative to its own folder)::

    [batch]
    sequences = ["sims/*", "/data/ecd/shapes_rotation"]   # paths or globs
    tasks = ["flow", "vo", "eval"]                       # any of these
    config = "base.toml"      # optional: the tables `pcaflow vo --config` takes
    shard_us = 0              # flow and VO on time shards of this length, µs (0: one pass)
    warmup_us = 0             # flow warm-up before each shard, µs (0: from the options)
    vo_overlap_us = 0         # VO shards: tracker warm-up before each, µs (0: 30 windows)
    max_retries = 2           # Ray retries of a job whose worker was lost

    [config.vo]               # inline tables on top of `config` (same names)
    max_events_per_window = 2000

    [grid]                    # every combination is one configuration
    "vo.window_us" = [20000, 40000]
    "pca.neighbourhood" = [7, 9]

    [eval]                    # keywords of evaluate_trajectory
    rpe_delta_s = 0.1

    [simulate.rot]            # a sequence simulated first, into OUT/simulated/rot/
    motion = "rotation"       # any SimulatorOptions field (and preset)
    duration_s = 0.4

Job = one sequence x one configuration; it runs its tasks in one Ray task (``flow`` writes
``flow.npz`` with the method ``vo.flow_method``; ``vo`` writes ``traj.txt``; ``eval``
evaluates that trajectory against the sequence's ground truth), except with ``shard_us``: the
flow is one Ray task per time shard plus a merge (:mod:`pcaflow.batch_jobs`), and the VO a
plan, one task per shard and a join (:mod:`pcaflow.vo.shards`). Outputs go to
``OUT/<sequence>/<config-hash>/`` with ``config.toml`` (the VO configuration used, loadable by
``pcaflow vo --config``) and ``status.json`` (written last; ``"done"`` jobs are skipped by the
next run); a failing job gets ``error.txt`` (its traceback) and the others go on.
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import hashlib
import itertools
import json
import os
import re
import socket
import sys
import time
import warnings
from pathlib import Path
from typing import Any

from pcaflow.atomic import atomic_open
from pcaflow.batch_status import STATUS, read_status
from pcaflow.config import apply_overrides, load_toml, to_toml
from pcaflow.errors import ConfigError, one_line

TASKS = ("flow", "vo", "eval")
BATCH_KEYS = {"sequences", "tasks", "config", "shard_us", "warmup_us", "vo_overlap_us",
              "max_retries"}
TOP_KEYS = {"batch", "config", "grid", "eval", "simulate"}
#: Folder of OUT that holds the sequences of the spec's [simulate.NAME] tables.
SIM_DIR = "simulated"
_SIM_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


@dataclasses.dataclass(frozen=True)
class Job:
    """One sequence x one configuration: ``name`` (the sequence's folder in OUT), ``path``,
    ``label`` (the grid values), ``overrides`` (tables on top of the defaults), ``vo_config``
    (resolved option dataclasses), ``method`` (flow method), ``eval`` (keywords of
    ``evaluate_trajectory``), ``tasks``, ``hash`` (of the resolved configuration),
    ``simulated`` (the sequence is a [simulate.NAME] table: ``path`` is relative to OUT)."""

    name: str
    path: str
    label: str
    overrides: dict
    vo_config: dict
    method: str
    eval: dict
    tasks: tuple
    hash: str
    simulated: bool = False

    def dir(self, out: Path) -> Path:
        return out / self.name / self.hash

    def sequence(self, out: Path) -> str:
        """Path of the job's sequence: its own, or ``OUT/simulated/<name>`` when simulated."""
        return str(out / self.path) if self.simulated else self.path


@dataclasses.dataclass(frozen=True)
class BatchSpec:
    """A validated spec: its ``jobs``, the run settings and ``simulations`` ((name,
    SimulatorOptions) of each [simulate.NAME] table)."""

    path: str
    jobs: tuple
    shard_us: int
    warmup_us: int
    max_retries: int
    simulations: tuple = ()
    vo_overlap_us: int = 0


def _int_setting(src, table, key, value, minimum) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ConfigError(f"{src}, [{table}] {key}: expected an integer >= {minimum}, got {value!r}")
    return value


def _sequence_paths(src: str, base: Path, patterns) -> list[str]:
    if isinstance(patterns, str):
        patterns = [patterns]
    if not isinstance(patterns, list) or not patterns or not all(isinstance(p, str) for p in patterns):
        raise ConfigError(f"{src}, [batch] sequences: expected a non-empty list of paths or globs")
    out = []
    for pat in patterns:
        full = pat if os.path.isabs(pat) else str(base / pat)
        if glob.has_magic(pat):
            hits = sorted(glob.glob(full))
            if not hits:
                raise ConfigError(f"{src}, [batch] sequences: {pat!r} matches nothing")
            out += hits
        else:
            out.append(full)        # a path that does not open fails its job, not the batch
    return list(dict.fromkeys(os.path.normpath(p) for p in out))


def _names(paths: list[str]) -> dict[str, str]:
    """Folder name of each sequence in OUT: its file or folder name, made unique by a short
    hash of the full path where two share one."""
    stem = {p: Path(p).name.split(".")[0] or "sequence" for p in paths}
    count: dict[str, int] = {}
    for s in stem.values():
        count[s] = count.get(s, 0) + 1
    return {p: s if count[s] == 1 else f"{s}-{hashlib.sha1(p.encode()).hexdigest()[:6]}"
            for p, s in stem.items()}


def _set_key(tables: dict, dotted: str, value, src: str) -> None:
    comp, _, field = dotted.partition(".")
    if not comp or not field or "." in field:
        raise ConfigError(f"{src}, [grid] {dotted!r}: expected a key 'table.option', e.g. "
                          f"\"vo.window_us\"")
    tables.setdefault(comp, {})[field] = value


def resolve_config(overrides: dict, src: str) -> tuple[dict, str]:
    """(VO configuration, flow method) of ``overrides`` on the defaults (ConfigError naming
    ``src`` for an unknown table or option or a bad value)."""
    from pcaflow.vo.pipeline import default_vo_options
    method = overrides.get("vo", {}).get("flow_method") or default_vo_options()["vo"].flow_method
    try:
        cfg = default_vo_options(method)
    except ConfigError as exc:
        raise ConfigError(f"{src}: vo.flow_method: {exc}") from None
    return apply_overrides(cfg, overrides, source=src), method


def config_hash(vo_config: dict, method: str, eval_options: dict) -> str:
    """12 hex digits of SHA-256 over the resolved configuration (every option, defaults
    included), the flow method and the evaluation options."""
    text = to_toml(vo_config) + json.dumps({"method": method, "eval": eval_options},
                                           sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def load_spec(path: str | os.PathLike) -> BatchSpec:
    """Read and validate a spec (see the module docstring); every problem is one ConfigError
    line naming the file and the key, raised before any work starts."""
    src = os.fspath(path)
    data = load_toml(src)
    base = Path(src).resolve().parent
    for k in data:
        if k not in TOP_KEYS:
            raise ConfigError(f"{src}: unknown table [{k}]; expected {', '.join(sorted(TOP_KEYS))}")
    batch = data.get("batch")
    if batch is None:
        raise ConfigError(f"{src}: missing table [batch] (with sequences = [...])")
    for k in batch:
        if k not in BATCH_KEYS:
            raise ConfigError(f"{src}, [batch]: unknown key {k!r}; expected one of "
                              f"{', '.join(sorted(BATCH_KEYS))}")
    simulations = _simulations(src, data.get("simulate", {}))
    if "sequences" not in batch and not simulations:
        raise ConfigError(f"{src}, [batch]: missing key 'sequences' (or a [simulate.NAME] table)")
    paths = _sequence_paths(src, base, batch["sequences"]) if "sequences" in batch else []
    tasks = batch.get("tasks", ["vo", "eval"])
    if (not isinstance(tasks, list) or not tasks or len(set(tasks)) != len(tasks)
            or not all(t in TASKS for t in tasks)):
        raise ConfigError(f"{src}, [batch] tasks: expected a list of distinct tasks from "
                          f"{', '.join(TASKS)}, got {tasks!r}")
    tasks = tuple(t for t in TASKS if t in tasks)
    shard_us = _int_setting(src, "batch", "shard_us", batch.get("shard_us", 0), 0)
    warmup_us = _int_setting(src, "batch", "warmup_us", batch.get("warmup_us", 0), 0)
    retries = _int_setting(src, "batch", "max_retries", batch.get("max_retries", 2), 0)
    vo_overlap_us = _int_setting(src, "batch", "vo_overlap_us", batch.get("vo_overlap_us", 0), 0)
    # base configuration: the file, then the inline [config.*] tables
    overrides: dict[str, dict] = {}
    if "config" in batch:
        if not isinstance(batch["config"], str):
            raise ConfigError(f"{src}, [batch] config: expected a path to a TOML file")
        cfile = batch["config"] if os.path.isabs(batch["config"]) else str(base / batch["config"])
        for comp, fields in load_toml(cfile).items():
            overrides.setdefault(comp, {}).update(fields)
    for comp, fields in data.get("config", {}).items():
        if not isinstance(fields, dict):
            raise ConfigError(f"{src}, [config] {comp}: expected a table [config.{comp}]")
        overrides.setdefault(comp, {}).update(fields)
    resolve_config(overrides, f"{src}, [config]")
    grid = data.get("grid", {})
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise ConfigError(f"{src}, [grid] {k!r}: expected a non-empty list of values")
    eval_options = _eval_options(src, data.get("eval", {}))
    keys = list(grid)
    points = []
    for values in itertools.product(*(grid[k] for k in keys)):
        point = {comp: dict(fields) for comp, fields in overrides.items()}
        for k, v in zip(keys, values):
            _set_key(point, k, v, src)
        label = ", ".join(f"{k}={v}" for k, v in zip(keys, values)) or "base"
        cfg, method = resolve_config(point, f"{src}, [grid] {label}")
        points.append((label, point, cfg, method, config_hash(cfg, method, eval_options)))
    names = _names(paths)
    for name, _ in simulations:
        taken = [p for p in paths if names[p] == name]
        if taken:
            raise ConfigError(f"{src}, [simulate.{name}]: the sequence {taken[0]} has the same "
                              f"name; rename the table")
    ev = eval_options if "eval" in tasks else {}
    out = tuple(Job(names[p], p, label, point, cfg, method, ev, tasks, h)
                for label, point, cfg, method, h in points for p in paths)
    out += tuple(Job(name, os.path.join(SIM_DIR, name), label, point, cfg, method, ev, tasks, h,
                     simulated=True)
                 for label, point, cfg, method, h in points for name, _ in simulations)
    if len({(j.name, j.hash) for j in out}) != len(out):
        raise ConfigError(f"{src}, [grid]: two grid points give the same configuration")
    return BatchSpec(src, out, shard_us, warmup_us, retries, simulations, vo_overlap_us)


def _simulations(src: str, table) -> tuple:
    """(name, SimulatorOptions) of each [simulate.NAME] table, validated."""
    from pcaflow.batch_jobs import datasets_module
    sim = datasets_module("simulator")
    if not isinstance(table, dict):
        raise ConfigError(f"{src}, [simulate]: expected tables [simulate.NAME]")
    fields = {f.name for f in dataclasses.fields(sim.SimulatorOptions)}
    out = []
    for name, keys in table.items():
        where = f"{src}, [simulate.{name}]"
        if not _SIM_NAME.fullmatch(name):
            raise ConfigError(f"{where}: expected a name of letters, digits, '-', '_' and '.'")
        if not isinstance(keys, dict):
            raise ConfigError(f"{where}: expected a table of simulator options")
        for k in keys:
            if k not in fields:
                raise ConfigError(f"{where}: unknown key {k!r}; expected one of "
                                  f"{', '.join(sorted(fields))}")
        try:
            options = sim.preset_options(**{k: tuple(v) if isinstance(v, list) else v
                                            for k, v in keys.items()})
        except (ConfigError, TypeError, ValueError) as exc:
            raise ConfigError(f"{where}: {one_line(exc, 300)}") from None
        out.append((name, options))
    return tuple(out)


def _eval_options(src: str, table: dict) -> dict:
    from pcaflow.vo.trajectory_metrics import EvaluationOptions
    fields = {f.name for f in dataclasses.fields(EvaluationOptions)}
    for k in table:
        if k not in fields:
            raise ConfigError(f"{src}, [eval]: unknown key {k!r}; expected one of "
                              f"{', '.join(sorted(fields))}")
    try:
        opts = EvaluationOptions(**{k: tuple(v) if isinstance(v, list) else v
                                    for k, v in table.items()})
    except (ConfigError, TypeError, ValueError) as exc:
        raise ConfigError(f"{src}, [eval]: {exc}") from None
    return {k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(opts).items()}


# -- status files ---------------------------------------------------------------------------------
def is_done(job: Job, out: Path) -> bool:
    st = read_status(job.dir(out))
    return bool(st and st.get("status") == "done" and set(job.tasks) <= set(st.get("tasks", [])))


def _finite(v):
    return None if isinstance(v, float) and v != v or v in (float("inf"), float("-inf")) else v


def write_status(job: Job, out: Path, status: str, metrics: dict, error: str | None = None,
                 tb: str | None = None) -> None:
    d = job.dir(out)
    d.mkdir(parents=True, exist_ok=True)
    if tb:
        with atomic_open(d / "error.txt") as f:
            f.write(tb)
    elif status == "done":
        (d / "error.txt").unlink(missing_ok=True)
    rec = {"status": status, "sequence": job.name, "path": job.sequence(out), "config": job.hash,
           "label": job.label, "method": job.method, "tasks": list(job.tasks),
           "grid": job.overrides, "eval": job.eval, "error": error,
           "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
           "metrics": {k: _finite(v) for k, v in metrics.items()}}
    with atomic_open(d / STATUS) as f:
        json.dump(rec, f, indent=1, default=str)


def write_config(job: Job, out: Path) -> None:
    d = job.dir(out)
    d.mkdir(parents=True, exist_ok=True)
    with atomic_open(d / "config.toml") as f:
        f.write(to_toml(job.vo_config, header=f"pcaflow batch: {job.name} [{job.label}] "
                        f"tasks {', '.join(job.tasks)}"))


# -- running ----------------------------------------------------------------------------------------
def run_batch(spec: BatchSpec | str | os.PathLike, out_dir: str | os.PathLike,
              address: str | None = None, *, num_cpus: int | None = None,
              progress: bool | None = None, log=None) -> dict:
    """Run every job of ``spec`` not yet done in ``out_dir``, then write the report.

    ``address``: None starts a local Ray instance with ``num_cpus`` (default: the machine's
    cores; logs under ``out_dir/ray`` when the path is short enough for Ray's sockets);
    ``"auto"`` or ``"ray://HOST:PORT"`` joins a running cluster. When Ray is already
    initialized in this process (a test's fixture, a notebook) it is used as it is.
    ``progress``: one updating line on a TTY (None: when stderr is a TTY), else plain lines.
    Returns ``{"done": n, "failed": n, "skipped": n, "report": path}``.
    """
    from pcaflow.batch_report import write_report
    spec = spec if isinstance(spec, BatchSpec) else load_spec(spec)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    sims = _simulations_to_run(spec, out)
    todo = [j for j in spec.jobs if not is_done(j, out)]
    sims = {name: opt for name, opt in sims.items() if any(j.name == name for j in todo)}
    skipped = len(spec.jobs) - len(todo)
    if skipped:
        log(f"batch: {skipped} of {len(spec.jobs)} jobs already done in {out}, skipped")
    counts = {"done": 0, "failed": 0}
    if todo:
        import ray  # noqa: F401 -- fails here, with the hint below, when the extra is missing
        started = _connect(address, num_cpus, out)
        try:
            counts = _run_jobs(spec, todo, out, progress, log, sims)
        finally:
            if started:
                import ray
                ray.shutdown()
    report = write_report(spec, out)
    log(f"batch: {counts['done']} done, {counts['failed']} failed, {skipped} skipped; "
        f"report: {report}")
    return {**counts, "skipped": skipped, "report": str(report)}


def _simulations_to_run(spec: BatchSpec, out: Path) -> dict:
    """{name: SimulatorOptions} of the spec's simulations not yet in ``OUT/simulated/``; a
    folder there that holds another simulation (or something else) is a ConfigError, so that
    jobs done on it are never mixed with jobs on the spec's sequence."""
    from pcaflow.batch_jobs import datasets_module
    sim = datasets_module("simulator")
    todo = {}
    for name, options in spec.simulations:
        d = out / SIM_DIR / name
        marker = d / "simulation.toml"
        if marker.is_file():
            try:
                have = sim.load_options(marker)
            except ConfigError:
                have = None
            if have == options:
                continue
            diff = next((f"{f.name} = {getattr(have, f.name)!r} there, "
                         f"{getattr(options, f.name)!r} in the spec"
                         for f in dataclasses.fields(options)
                         if have is not None and getattr(have, f.name) != getattr(options, f.name)),
                        "unreadable options")
            raise ConfigError(f"{d}: holds another simulation than [simulate.{name}] of "
                              f"{spec.path} ({diff}); remove it or use another --out")
        if d.exists() and (not d.is_dir() or any(d.iterdir())):
            raise ConfigError(f"{d}: exists and is not a simulation (no simulation.toml); "
                              f"remove it or use another --out")
        todo[name] = options
    return todo


def _connect(address: str | None, num_cpus: int | None, out: Path) -> bool:
    """Initialize Ray; returns whether this call started it (and so shuts it down)."""
    import ray
    if ray.is_initialized():
        return False
    if address is None:
        kw: dict[str, Any] = {}
        logs = (out / "ray").resolve()
        if len(str(logs)) <= 50:    # Ray's socket paths under it must stay below 107 bytes
            kw["_temp_dir"] = str(logs)
        ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False,
                 log_to_driver=False, configure_logging=False, **kw)
        return True
    _check_reachable(address)
    # the Ray client's proxy starts a server per connection, and on a loaded machine that
    # server sometimes fails to come up ("Initialization failure from server", seen once in
    # ten CI runs of the two-node test): a ray:// join is tried up to three times
    attempts = _CLIENT_ATTEMPTS if address.startswith("ray://") else 1
    for attempt in range(1, attempts + 1):
        try:
            with warnings.catch_warnings():     # the client's timeout warning repeats the error
                warnings.simplefilter("ignore")
                ray.init(address=address, log_to_driver=False, configure_logging=False)
            return True
        except Exception as exc:  # noqa: BLE001 -- Ray raises ConnectionError, RuntimeError, ...
            if isinstance(exc, ConnectionAbortedError) and attempt < attempts:
                with contextlib.suppress(Exception):
                    ray.shutdown()
                time.sleep(2.0)
                continue
            tries = f", {attempt} tries" if attempt > 1 else ""
            raise ConfigError(f"--address {address}: cannot join the Ray cluster "
                              f"({type(exc).__name__}: {' '.join(str(exc).split())[:200]}"
                              f"{tries})") from None
    return True


#: Tries of a ``ray://`` join (:func:`_connect`).
_CLIENT_ATTEMPTS = 3


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """ConfigError unless something accepts a TCP connection at a GCS address ``HOST:PORT``:
    ``ray.init`` on one where nothing listens waits for minutes instead of failing. ``auto``
    and ``ray://`` are left to Ray (the client fails by itself within about 30 s, and a bare
    TCP probe of its proxy makes the client's next connection fail)."""
    m = re.fullmatch(r"(\[[^\]]+\]|[^:/\[\]]+):(\d+)", address)
    if m is None:
        return
    host, port = m.group(1).strip("[]"), int(m.group(2))
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as exc:
        raise ConfigError(f"--address {address}: cannot join the Ray cluster (nothing answers "
                          f"at {host}:{port}: {exc.strerror or type(exc).__name__})") from None


def _run_jobs(spec: BatchSpec, todo: list[Job], out: Path, progress: bool | None, log,
              sims: dict) -> dict:
    import ray

    from pcaflow import batch_jobs as bj
    from pcaflow.batch_progress import ProgressLine, make_tracker
    # SPREAD: jobs are independent and CPU-bound, so they go to every node of a cluster as
    # soon as it is free; Ray's default packs tasks onto the submitting node first, and short
    # jobs could all run there while another node sat idle
    opts = {"max_retries": spec.max_retries, "num_cpus": 1, "scheduling_strategy": "SPREAD"}
    job_task = ray.remote(**opts)(_job_task)
    plan_task = ray.remote(**opts)(_after)
    shard_task = ray.remote(**opts)(_guarded_call)
    sim_task = ray.remote(**opts)(_guarded_call)
    if sims:
        log(f"batch: simulating {', '.join(sims)} into {out / SIM_DIR}")
    # a job of a simulated sequence takes its simulation's result as an argument: Ray starts
    # it when the simulation is done, and the job fails with the simulation's error
    made = {name: sim_task.remote(_simulate, str(out / SIM_DIR / name), opt)
            for name, opt in sims.items()}
    tracker = make_tracker()
    line = ProgressLine(len(todo), tracker, enabled=progress, log=log)
    pending: dict = {}          # ObjectRef -> (job, kind, extra)
    state: dict = {}            # job key -> {"parts": remaining, "metrics": {}, "t0": ...}

    def key(j):
        return (j.name, j.hash)

    for j in todo:
        write_config(j, out)
        jd = str(j.dir(out))
        sharded = "flow" in j.tasks and spec.shard_us > 0 and j.method in bj.SHARDABLE_METHODS
        # VO (and the evaluation of its trajectory) on shards whose windows are joined
        vo_sharded = spec.shard_us > 0 and ("vo" in j.tasks or "eval" in j.tasks)
        rest = tuple(t for t in j.tasks if not (t == "flow" and sharded)
                     and not (t in ("vo", "eval") and vo_sharded))
        state[key(j)] = {"parts": (1 if rest else 0) + (1 if sharded else 0)
                         + (1 if vo_sharded else 0), "metrics": {},
                         "error": None, "tb": None, "t0": time.monotonic()}
        seq, dep = j.sequence(out), made.get(j.name)
        if rest:
            pending[job_task.remote(j, seq, jd, rest, tracker, dep)] = (j, "job", None)
        if sharded:
            pending[plan_task.remote(dep, bj.time_range, seq)] = (j, "plan", None)
        if vo_sharded:
            pending[plan_task.remote(dep, bj.vo_plan, seq, j.vo_config, spec.shard_us,
                                     spec.warmup_us, spec.vo_overlap_us)] = (j, "voplan", None)

    def part_done(j, metrics=None, error=None, tb=None):
        st = state[key(j)]
        st["metrics"].update(metrics or {})
        if error and not st["error"]:
            st["error"], st["tb"] = error, tb
        st["parts"] -= 1
        if st["parts"] == 0:
            m = st["metrics"]
            # wall_s: seconds of work in the workers (queueing and a simulation excluded), so
            # that events_per_s is a job's own rate; elapsed_s: from submission to the end
            m["elapsed_s"] = time.monotonic() - st["t0"]
            m["wall_s"] = (m.get("task_s", 0.0) + m.get("shard_wall_s", 0.0)
                           + m.get("merge_wall_s", 0.0) + m.get("vo_shard_wall_s", 0.0)
                           + m.get("vo_join_wall_s", 0.0)) or m["elapsed_s"]
            if m.get("events"):
                m["events_per_s"] = m["events"] / m["wall_s"]
            status = "failed" if st["error"] else "done"
            write_status(j, out, status, m, st["error"], st["tb"])
            line.finished(j, status, st["error"])

    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
        line.draw(len(pending))
        for ref in ready:
            j, kind, extra = pending.pop(ref)
            try:
                res = ray.get(ref)
            except Exception as exc:  # noqa: BLE001 -- a lost worker beyond its retries, ...
                part_done(j, error=f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}",
                          tb=str(exc))
                continue
            if not res["ok"]:
                part_done(j, error=res["error"], tb=res["traceback"])
            elif kind == "job":
                part_done(j, res["result"])
            elif kind == "plan":
                first, last, _n = res["result"]
                bounds = bj.shard_bounds(first, last, spec.shard_us)
                options = bj.flow_options(j.method, j.overrides)
                warm = spec.warmup_us or bj.default_warmup_us(j.method, options)
                seq = j.sequence(out)
                refs = [shard_task.remote(bj.flow_shard, seq, str(j.dir(out)), j.method,
                                          j.overrides, k, b, first, warm)
                        for k, b in enumerate(bounds)]
                merge = ray.remote(**opts)(_merge_task)
                pending[merge.remote(j, seq, str(j.dir(out)), bounds, first, *refs)] = (
                    j, "merge", None)
            elif kind == "voplan":
                plan, seq, jd = res["result"], j.sequence(out), str(j.dir(out))
                refs = [shard_task.remote(bj.vo_shard, seq, j.vo_config, plan, s.k)
                        for s in plan.shards]
                join = ray.remote(**opts)(_vo_join_task)
                pending[join.remote(j, seq, jd, plan, *refs)] = (j, "vojoin", None)
            elif kind in ("merge", "vojoin"):
                part_done(j, res["result"])
    line.close()
    return {"done": line.n_done, "failed": line.n_failed}


def _guarded_call(fn, *args):
    from pcaflow import batch_jobs as bj
    return bj.guarded(fn, *args)


def _after(dep, fn, *args):
    """``fn(*args)`` guarded, unless ``dep`` (a simulation's result, or None) failed."""
    if dep is not None and not dep["ok"]:
        return _simulation_failed(dep)
    return _guarded_call(fn, *args)


def _simulate(seq_dir: str, options) -> dict:
    from pcaflow import batch_jobs as bj
    return bj.simulate_sequence(seq_dir, options)


def _simulation_failed(dep: dict) -> dict:
    return {**dep, "error": f"simulation failed: {dep['error']}"}


def _job_task(job: Job, seq_path: str, job_dir: str, tasks: tuple, tracker, dep=None) -> dict:
    """The tasks of one job in one worker (flow unsharded, then VO, then evaluation), after
    ``dep`` (its sequence's simulation, or None). ``task_s``: seconds in this worker;
    ``node``: the Ray node that ran it."""
    import ray

    from pcaflow import batch_jobs as bj
    if dep is not None and not dep["ok"]:
        return _simulation_failed(dep)

    def run():
        t0 = time.monotonic()
        report = tracker.reporter(f"{job.name}/{job.hash}")
        metrics = {}
        try:
            if "flow" in tasks:
                metrics.update(bj.run_flow_task(seq_path, job_dir, job.method, job.overrides,
                                                progress=report))
            if "vo" in tasks or "eval" in tasks:
                metrics.update(bj.run_vo_task(seq_path, job_dir, job.vo_config,
                                              job.eval if "eval" in tasks else None,
                                              progress=report))
        finally:
            report.close()
        metrics["task_s"] = time.monotonic() - t0
        metrics["node"] = ray.get_runtime_context().get_node_id()
        return metrics
    return bj.guarded(run)


def _merge_task(job: Job, seq_path: str, job_dir: str, bounds, first_us, *shards) -> dict:
    from pcaflow import batch_jobs as bj
    failed = [s for s in shards if not s["ok"]]
    if failed:
        return failed[0]
    return bj.guarded(bj.merge_shards, seq_path, job_dir, job.method, job.overrides,
                      [s["result"] for s in shards], bounds, first_us)


def _vo_join_task(job: Job, seq_path: str, job_dir: str, plan, *shards) -> dict:
    from pcaflow import batch_jobs as bj
    failed = [s for s in shards if not s["ok"]]
    if failed:
        return failed[0]
    return bj.guarded(bj.vo_join, seq_path, job_dir, job.vo_config,
                      job.eval if "eval" in job.tasks else None, plan,
                      [s["result"] for s in shards])
