"""SIGKILL campaign: kill ``flow``, ``vo``, ``convert``, ``simulate`` and ``eval --report`` at
random moments, then check what a kill leaves and what the next run cleans up.

For every command a reference run (twice: which outputs are byte-for-byte reproducible) fixes
the names and contents of a complete output. Each trial runs the command in a fresh folder and
SIGKILLs it after a random delay (half of the trials uniform over 0 .. 95 % of the median wall
time of the last complete runs, half over 40 .. 95 %, where the writing happens); a run that ends
before its kill is counted but does not count as a kill, and trials go on until ``--trials``
kills per command. Then:

* every name the reference run wrote is absent or complete: a directory output holds all its
  files; a file is byte-identical to the reference where the reference is reproducible, and
  otherwise readable by its reader (flow ``.npz``, HDF5, JSON, TOML, PNG, HTML, text);
* anything else in the folder is a temporary the kill left behind (counted, not a failure);
* the same command is run again to completion in the same folder: afterwards the folder holds
  exactly the reference names, every one complete, and no temporary.

Run by ``make fuzz`` after the mutation campaign::

    .venv/bin/python tests/fuzz_kill.py --trials 20 [--commands flow,vo] [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from collections import Counter
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SHARED = Path(os.environ.get("PCAFLOW_SHARED_DATA", HERE.parents[0].parent / "shared" / "data"))
#: A run that takes longer than this (s) fails the campaign (nothing here takes a tenth of it).
RUN_TIMEOUT_S = 600
#: The cleanup of the next run removes only leftovers older than this (s, pcaflow.atomic).
LEFTOVER_AGE_S = 1.0


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "pcaflow.apps.cli", *args]


def commands(inputs: Path) -> dict[str, list[str]]:
    """argv of every command, writing into the current directory (relative output names)."""
    ecd = str(SHARED / "ecd_windows" / "shapes_translation")
    sim = str(inputs / "sim")
    return {
        "flow": _cli("flow", ecd, "--out", "f.npz", "-q"),
        "vo": _cli("vo", sim, "--out", "traj.txt", "-q"),
        "convert": _cli("convert", ecd, "events.h5", "-q"),
        "simulate": _cli("simulate", "sim", "--duration", "0.3", "--seed", "4"),
        "eval": _cli("eval", sim, str(inputs / "est.tum"), "--report", "report", "-q"),
    }


def make_inputs(inputs: Path) -> None:
    """A short simulated sequence (input of ``vo`` and ``eval``) and an estimate for ``eval``:
    its ground truth as TUM with 2 cm of seeded noise on the positions."""
    inputs.mkdir(parents=True, exist_ok=True)
    subprocess.run(_cli("simulate", str(inputs / "sim"), "--duration", "0.4", "--seed", "3"),
                   check=True, stdout=subprocess.DEVNULL, timeout=RUN_TIMEOUT_S)
    from pcaflow.datasets.formats.trajectory_io import read_ecd_groundtruth, write_tum
    from pcaflow.datasets.trajectory import Trajectory
    gt = read_ecd_groundtruth(inputs / "sim" / "groundtruth.txt")
    rng = np.random.default_rng(7)
    write_tum(inputs / "est.tum", Trajectory(gt.t_us, gt.p_w_b + rng.normal(0, 0.02, gt.p_w_b.shape),
                                             gt.quat_xyzw))


def _files(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` by its relative path, with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def _readable(path: Path) -> str:
    """'' when ``path`` is a complete file of its kind, else what is wrong."""
    try:
        data = path.read_bytes()
        name = path.name
        if not data:
            return "empty"
        if name.endswith(".images.npz"):
            with np.load(path) as z:
                if len(z["k"]) != len(z["images"]):
                    return "k and images differ in length"
        elif name.endswith(".npz"):
            from pcaflow.datasets.formats.flow_file import read_flow_file
            cols = read_flow_file(path)
            if not len(cols["t_us"]):
                return "no rows"
        elif name.endswith((".h5", ".hdf5")):
            from pcaflow.datasets import open_events
            open_events(path).read()
        elif name.endswith(".json"):
            json.loads(data)
        elif name.endswith(".toml"):
            tomllib.loads(data.decode())
        elif name.endswith(".png"):
            if not (data.startswith(b"\x89PNG") and data[-8:-4] == b"IEND"):
                return "not a whole PNG"
        elif name.endswith(".html"):
            if not data.rstrip().endswith(b"</html>"):
                return "HTML not closed"
        else:
            data.decode()
            if not data.endswith(b"\n"):
                return "text not ending in a newline"
    except Exception as exc:  # noqa: BLE001 - any failure to read is what this reports
        return f"{type(exc).__name__}: {' '.join(str(exc).split())[:120]}"
    return ""


class Reference:
    """What a complete output of one command is: top-level names, files and reproducibility."""

    def __init__(self, argv: list[str], work: Path):
        runs = []
        for k in range(2):
            d = work / f"ref{k}"
            d.mkdir(parents=True)
            t0 = time.monotonic()
            subprocess.run(argv, cwd=d, check=True, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, timeout=RUN_TIMEOUT_S)
            runs.append((time.monotonic() - t0, d))
        self.seconds = sum(s for s, _ in runs) / len(runs)
        self.top = sorted(os.listdir(runs[0][1]))
        self.files = _files(runs[0][1])
        other = _files(runs[1][1])
        #: files whose bytes do not change between runs (compared exactly)
        self.exact = {n for n, b in self.files.items() if other.get(n) == b}

    def check_file(self, rel: str, path: Path) -> str:
        if rel not in self.files:
            return "not in a complete output"
        if rel in self.exact:
            return "" if path.read_bytes() == self.files[rel] else "differs from the reference"
        return _readable(path)

    def check(self, folder: Path) -> tuple[list[str], list[str]]:
        """(names that are not complete outputs with why, temporaries) in ``folder``."""
        broken, temporaries = [], []
        for name in sorted(os.listdir(folder)):
            path = folder / name
            if name not in self.top:
                temporaries.append(name)
                continue
            if path.is_dir():
                got = _files(path)
                want = {r for r in self.files if r.startswith(name + "/")}
                missing = sorted(want - {f"{name}/{r}" for r in got})
                if missing:
                    broken.append(f"{name}/ lacks {', '.join(missing[:3])}")
                for r in got:
                    why = self.check_file(f"{name}/{r}", path / r)
                    if why:
                        broken.append(f"{name}/{r}: {why}")
            else:
                why = self.check_file(name, path)
                if why:
                    broken.append(f"{name}: {why}")
        return broken, temporaries


def trial(argv: list[str], ref: Reference, folder: Path, delay_s: float) -> dict:
    """Kill one run after ``delay_s``, check the folder, run again to completion, check again."""
    folder.mkdir(parents=True)
    proc = subprocess.Popen(argv, cwd=folder, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        proc.wait(timeout=delay_s)
        finished = True
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # its own session: the run and any child of it
        proc.wait(timeout=RUN_TIMEOUT_S)
        finished = False
    broken, temporaries = ref.check(folder)
    time.sleep(LEFTOVER_AGE_S + 0.1)
    t0 = time.monotonic()
    rerun = subprocess.run(argv, cwd=folder, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                           text=True, timeout=RUN_TIMEOUT_S)
    rerun_seconds = time.monotonic() - t0
    broken_after, left_after = ref.check(folder)
    missing_after = sorted(set(ref.top) - set(os.listdir(folder)))
    return {"delay_s": delay_s, "finished_before_kill": finished, "returncode": proc.returncode,
            "broken": broken, "temporaries": temporaries, "rerun_returncode": rerun.returncode,
            "rerun_stderr": rerun.stderr.strip()[-300:], "rerun_seconds": rerun_seconds,
            "cleanup_notes": rerun.stderr.count("left behind by an interrupted run"),
            "broken_after_rerun": broken_after + [f"{n}: missing" for n in missing_after],
            "temporaries_after_rerun": left_after}


def _failed(r: dict) -> bool:
    return bool(r["broken"] or r["broken_after_rerun"] or r["temporaries_after_rerun"]
                or r["rerun_returncode"] != 0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="SIGKILL campaign over pcaflow's writing commands")
    ap.add_argument("--trials", type=int, default=20,
                    help="kills per command (runs that end before their kill are extra trials, "
                         "up to 3 x this many)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the kill moments")
    ap.add_argument("--commands", default=None,
                    help="comma-separated subset of flow,vo,convert,simulate,eval")
    ap.add_argument("--json", type=Path, default=None, help="write every trial here")
    args = ap.parse_args(argv)
    if not SHARED.is_dir():
        print(f"fuzz-kill: the real recordings folder {SHARED} is absent", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    results: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory(prefix="pcaflow-kill-") as tmp:
        tmp = Path(tmp)
        make_inputs(tmp / "inputs")
        cmds = commands(tmp / "inputs")
        names = args.commands.split(",") if args.commands else list(cmds)
        for name in names:
            ref = Reference(cmds[name], tmp / name)
            print(f"{name}: reference run {ref.seconds:.1f} s, outputs {', '.join(ref.top)} "
                  f"({len(ref.exact)} of {len(ref.files)} files reproducible byte for byte)",
                  flush=True)
            out, durations, k = [], [ref.seconds] * 2, 0
            # a run that ends before its kill is no kill trial: go on until --trials kills
            while sum(not r["finished_before_kill"] for r in out) < args.trials \
                    and k < 3 * args.trials:
                # kill moments scaled to the recent complete runs (the load of the machine varies)
                seconds = float(np.median(durations[-5:]))
                lo = 0.0 if k % 2 == 0 else 0.4 * seconds
                delay = float(rng.uniform(lo, 0.95 * seconds))
                r = trial(cmds[name], ref, tmp / name / f"trial{k}", delay)
                out.append(r)
                durations.append(r["rerun_seconds"])
                if _failed(r):
                    print(f"    trial {k} (kill at {delay:.2f} s): {json.dumps(r)[:600]}")
                shutil.rmtree(tmp / name / f"trial{k}", ignore_errors=True)
                k += 1
            results[name] = out
            print(f"    {_row(name, out)}", flush=True)
    print()
    print("| command | trials | killed | finished before the kill | kills leaving temporaries "
          "| final path broken | next run: cleanup notes | next run: temporaries left "
          "| next run: output incomplete |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, out in results.items():
        print(_row(name, out))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    failed = sum(_failed(r) for out in results.values() for r in out)
    print(f"\n{sum(map(len, results.values()))} trials, {failed} failed")
    return 1 if failed else 0


def _row(name: str, out: list[dict]) -> str:
    c = Counter()
    for r in out:
        c["killed"] += not r["finished_before_kill"]
        c["finished"] += r["finished_before_kill"]
        c["debris"] += bool(r["temporaries"])
        c["broken"] += bool(r["broken"])
        c["notes"] += r["cleanup_notes"]
        c["left"] += bool(r["temporaries_after_rerun"])
        c["incomplete"] += bool(r["broken_after_rerun"]) or r["rerun_returncode"] != 0
    return (f"| {name} | {len(out)} | {c['killed']} | {c['finished']} | {c['debris']} | "
            f"{c['broken']} | {c['notes']} | {c['left']} | {c['incomplete']} |")


if __name__ == "__main__":
    sys.exit(main())
