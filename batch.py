"""``pcaflow batch``: a grid of jobs (sequences x configurations x tasks) on Ray, resumable,
with an aggregate report.

A spec is a TOML file (paths in it are relative to its own folder)::

    [batch]
    sequences = ["sims/*", "/data/ecd/shapes_rotation"]   # paths or globs
    tasks = ["flow", "vo", "eval"]                       # any of these
    config = "base.toml"      # optional: the tables `pcaflow vo --config` takes
    shard_us = 0              # flow on time shards of this length, µs (0: one pass)
    warmup_us = 0             # warm-up before each shard, µs (0: from the options)
    max_retries = 2           # Ray retries of a job whose worker was lost

    [config.vo]               # inline tables on top of `config` (same names)
    max_events_per_window = 2000

    [grid]                    # every combination is one configuration
    "vo.window_us" = [20000, 40000]
    "pca.neighbourhood" = [7, 9]

    [eval]                    # keywords of evaluate_trajectory
    rpe_delta_s = 0.1

Job = one sequence x one configuration; it runs its tasks in one Ray task (``flow`` writes
``flow.npz`` with the method ``vo.flow_method``; ``vo`` writes ``traj.txt``; ``eval``
evaluates that trajectory against the sequence's ground truth), except a sharded flow, which
is one Ray task per time shard plus a merge (:mod:`pcaflow.batch_jobs`). Outputs go to
``OUT/<sequence>/<config-hash>/`` with ``config.toml`` (the VO configuration used, loadable by
``pcaflow vo --config``) and ``status.json`` (written last; ``"done"`` jobs are skipped by the
next run); a failing job gets ``error.txt`` (its traceback) and the others go on.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import itertools
import json
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any

from pcaflow.atomic import atomic_open
from pcaflow.config import apply_overrides, load_toml, to_toml
from pcaflow.errors import ConfigError

TASKS = ("flow", "vo", "eval")
BATCH_KEYS = {"sequences", "tasks", "config", "shard_us", "warmup_us", "max_retries"}
TOP_KEYS = {"batch", "config", "grid", "eval"}
STATUS = "status.json"


@dataclasses.dataclass(frozen=True)
class Job:
    """One sequence x one configuration: ``name`` (the sequence's folder in OUT), ``path``,
    ``label`` (the grid values), ``overrides`` (tables on top of the defaults), ``vo_config``
    (resolved option dataclasses), ``method`` (flow method), ``eval`` (keywords of
    ``evaluate_trajectory``), ``tasks``, ``hash`` (of the resolved configuration)."""

    name: str
    path: str
    label: str
    overrides: dict
    vo_config: dict
    method: str
    eval: dict
    tasks: tuple
    hash: str

    def dir(self, out: Path) -> Path:
        return out / self.name / self.hash


@dataclasses.dataclass(frozen=True)
class BatchSpec:
    """A validated spec: its ``jobs`` and the run settings."""

    path: str
    jobs: tuple
    shard_us: int
    warmup_us: int
    max_retries: int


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
    if "sequences" not in batch:
        raise ConfigError(f"{src}, [batch]: missing key 'sequences'")
    paths = _sequence_paths(src, base, batch["sequences"])
    tasks = batch.get("tasks", ["vo", "eval"])
    if (not isinstance(tasks, list) or not tasks or len(set(tasks)) != len(tasks)
            or not all(t in TASKS for t in tasks)):
        raise ConfigError(f"{src}, [batch] tasks: expected a list of distinct tasks from "
                          f"{', '.join(TASKS)}, got {tasks!r}")
    tasks = tuple(t for t in TASKS if t in tasks)
    shard_us = _int_setting(src, "batch", "shard_us", batch.get("shard_us", 0), 0)
    warmup_us = _int_setting(src, "batch", "warmup_us", batch.get("warmup_us", 0), 0)
    retries = _int_setting(src, "batch", "max_retries", batch.get("max_retries", 2), 0)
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
    jobs = []
    for values in itertools.product(*(grid[k] for k in keys)):
        point = {comp: dict(fields) for comp, fields in overrides.items()}
        for k, v in zip(keys, values):
            _set_key(point, k, v, src)
        label = ", ".join(f"{k}={v}" for k, v in zip(keys, values)) or "base"
        cfg, method = resolve_config(point, f"{src}, [grid] {label}")
        h = config_hash(cfg, method, eval_options)
        for p in paths:
            jobs.append((p, label, point, cfg, method, h))
    names = _names(paths)
    ev = eval_options if "eval" in tasks else {}
    out = tuple(Job(names[p], p, label, point, cfg, method, ev, tasks, h)
                for p, label, point, cfg, method, h in jobs)
    if len({(j.name, j.hash) for j in out}) != len(out):
        raise ConfigError(f"{src}, [grid]: two grid points give the same configuration")
    return BatchSpec(src, out, shard_us, warmup_us, retries)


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
def read_status(job_dir: Path) -> dict | None:
    try:
        with open(job_dir / STATUS, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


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
    rec = {"status": status, "sequence": job.name, "path": job.path, "config": job.hash,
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
    todo = [j for j in spec.jobs if not is_done(j, out)]
    skipped = len(spec.jobs) - len(todo)
    if skipped:
        log(f"batch: {skipped} of {len(spec.jobs)} jobs already done in {out}, skipped")
    counts = {"done": 0, "failed": 0}
    if todo:
        import ray  # noqa: F401 -- fails here, with the hint below, when the extra is missing
        started = _connect(address, num_cpus, out)
        try:
            counts = _run_jobs(spec, todo, out, progress, log)
        finally:
            if started:
                import ray
                ray.shutdown()
    report = write_report(spec, out)
    log(f"batch: {counts['done']} done, {counts['failed']} failed, {skipped} skipped; "
        f"report: {report}")
    return {**counts, "skipped": skipped, "report": str(report)}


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
    try:
        with warnings.catch_warnings():     # the client's timeout warning repeats the error
            warnings.simplefilter("ignore")
            ray.init(address=address, log_to_driver=False, configure_logging=False)
    except Exception as exc:  # noqa: BLE001 -- Ray raises ConnectionError, RuntimeError, ...
        raise ConfigError(f"--address {address}: cannot join the Ray cluster "
                          f"({type(exc).__name__}: {' '.join(str(exc).split())[:200]})") from None
    return True


def _run_jobs(spec: BatchSpec, todo: list[Job], out: Path, progress: bool | None, log) -> dict:
    import ray

    from pcaflow import batch_jobs as bj
    from pcaflow.batch_progress import ProgressLine, make_tracker
    opts = {"max_retries": spec.max_retries, "num_cpus": 1}
    job_task = ray.remote(**opts)(_job_task)
    plan_task = ray.remote(**opts)(_guarded_call)
    shard_task = ray.remote(**opts)(_guarded_call)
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
        rest = tuple(t for t in j.tasks if t != "flow" or not sharded)
        state[key(j)] = {"parts": (1 if rest else 0) + (1 if sharded else 0), "metrics": {},
                         "error": None, "tb": None, "t0": time.monotonic()}
        if rest:
            pending[job_task.remote(j, jd, rest, tracker)] = (j, "job", None)
        if sharded:
            pending[plan_task.remote(bj.time_range, j.path)] = (j, "plan", None)

    def part_done(j, metrics=None, error=None, tb=None):
        st = state[key(j)]
        st["metrics"].update(metrics or {})
        if error and not st["error"]:
            st["error"], st["tb"] = error, tb
        st["parts"] -= 1
        if st["parts"] == 0:
            wall = time.monotonic() - st["t0"]
            m = st["metrics"]
            m["wall_s"] = wall
            if m.get("events"):
                m["events_per_s"] = m["events"] / wall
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
                refs = [shard_task.remote(bj.flow_shard, j.path, str(j.dir(out)), j.method,
                                          j.overrides, k, b, first, warm)
                        for k, b in enumerate(bounds)]
                merge = ray.remote(**opts)(_merge_task)
                pending[merge.remote(j, str(j.dir(out)), bounds, first, *refs)] = (j, "merge", None)
            elif kind == "merge":
                part_done(j, res["result"])
    line.close()
    return {"done": line.n_done, "failed": line.n_failed}


def _guarded_call(fn, *args):
    from pcaflow import batch_jobs as bj
    return bj.guarded(fn, *args)


def _job_task(job: Job, job_dir: str, tasks: tuple, tracker) -> dict:
    """The tasks of one job in one worker (flow unsharded, then VO, then evaluation)."""
    from pcaflow import batch_jobs as bj

    def run():
        report = tracker.reporter(f"{job.name}/{job.hash}")
        metrics = {}
        try:
            if "flow" in tasks:
                metrics.update(bj.run_flow_task(job.path, job_dir, job.method, job.overrides,
                                                progress=report))
            if "vo" in tasks or "eval" in tasks:
                metrics.update(bj.run_vo_task(job.path, job_dir, job.vo_config,
                                              job.eval if "eval" in tasks else None,
                                              progress=report))
        finally:
            report.close()
        return metrics
    return bj.guarded(run)


def _merge_task(job: Job, job_dir: str, bounds, first_us, *shards) -> dict:
    from pcaflow import batch_jobs as bj
    failed = [s for s in shards if not s["ok"]]
    if failed:
        return failed[0]
    return bj.guarded(bj.merge_shards, job.path, job_dir, job.method, job.overrides,
                      [s["result"] for s in shards], bounds, first_us)
