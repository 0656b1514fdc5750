"""``pcaflow batch --address`` on a real two-node Ray cluster started on this machine: a head
(``ray start --head``) and a second node (``ray start --address HEAD``), each with one CPU, its
own --temp-dir and its own ports, both torn down after the test by the ids of the processes
started here (``ray stop`` would stop every Ray instance on the machine, other tests' too)."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="pcaflow[cluster] (ray) is not installed")
psutil = pytest.importorskip("psutil", reason="psutil (a dependency of ray[default]) is missing")

#: starts two Ray nodes and runs a batch on them (about 40 s): not in the fast lane
pytestmark = pytest.mark.slow

RAY = str(Path(sys.executable).with_name("ray"))
PCAFLOW = [sys.executable, "-m", "pcaflow.apps.cli"]
#: Ports of one node that Ray otherwise takes from fixed defaults (two nodes on one host, or
#: another test's instance, would collide) or picks itself.
NODE_PORTS = ("--node-manager-port", "--object-manager-port", "--dashboard-agent-listen-port",
              "--dashboard-agent-grpc-port", "--runtime-env-agent-port", "--metrics-export-port")


def _free_ports(n: int) -> list[int]:
    socks = []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _stop(proc: subprocess.Popen, timeout: float = 20.0) -> None:
    """SIGTERM to a ``ray start --block`` process (it stops the node's processes), then
    SIGKILL to whatever of its process tree is left: only processes started here."""
    try:
        tree = [psutil.Process(proc.pid), *psutil.Process(proc.pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        return
    proc.send_signal(signal.SIGTERM)
    _, alive = psutil.wait_procs(tree, timeout=timeout)
    for p in alive:
        p.kill()
    psutil.wait_procs(alive, timeout=5)


@pytest.fixture
def two_nodes(tmp_path):
    """(GCS address, client address, node ids) of a head and a second node, one CPU each."""
    tag = f"pcaflow-2n-{os.getpid()}"
    temp = {"head": Path("/tmp") / f"{tag}-h", "node": Path("/tmp") / f"{tag}-n"}  # short:
    ports = _free_ports(3 + 2 * len(NODE_PORTS))                # Ray's socket paths
    gcs, client, dashboard = ports[:3]
    own = {"head": ports[3:3 + len(NODE_PORTS)], "node": ports[3 + len(NODE_PORTS):]}
    procs: dict[str, subprocess.Popen] = {}
    logs = {k: tmp_path / f"ray-{k}.log" for k in temp}

    def start(kind, *args):
        flags = [a for pair in zip(NODE_PORTS, map(str, own[kind])) for a in pair]
        with open(logs[kind], "w") as log:
            procs[kind] = subprocess.Popen(
                [RAY, "start", *args, "--block", "--num-cpus", "1", "--temp-dir",
                 str(temp[kind]), "--disable-usage-stats", *flags],
                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)

    def log_text():
        return "\n".join(f"--- {k}:\n{p.read_text()[-3000:]}" for k, p in logs.items()
                         if p.exists())

    try:
        start("head", "--head", "--port", str(gcs), "--ray-client-server-port", str(client),
              "--include-dashboard", "false", "--dashboard-port", str(dashboard))
        # the address the head tells the other nodes to use (its node IP, not localhost)
        address = None
        deadline = time.monotonic() + 120
        while address is None and time.monotonic() < deadline:
            assert procs["head"].poll() is None, f"ray start --head exited:\n{log_text()}"
            m = re.search(r"ray start --address='([^']+)'", logs["head"].read_text())
            address = m and m.group(1)
            time.sleep(0.2)
        assert address, f"the head did not start in 120 s:\n{log_text()}"
        start("node", "--address", address)
        code = ("import json, ray\nray.init(address=%r, log_to_driver=False)\n"
                "print(json.dumps([n['NodeID'] for n in ray.nodes() if n['Alive']]))" % address)
        nodes: list = []
        while len(nodes) < 2 and time.monotonic() < deadline:
            assert procs["node"].poll() is None, f"ray start --address exited:\n{log_text()}"
            res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                 timeout=60)
            nodes = json.loads(res.stdout.splitlines()[-1]) if res.returncode == 0 else []
            time.sleep(0.5)
        assert len(nodes) == 2, f"the second node did not join in 120 s:\n{log_text()}"
        yield address, f"ray://{address.rsplit(':', 1)[0]}:{client}", set(nodes)
    finally:
        for kind in ("node", "head"):     # the head last: a node without it waits to rejoin
            if kind in procs:
                _stop(procs[kind])
        for d in temp.values():
            shutil.rmtree(d, ignore_errors=True)


SPEC = """
[batch]
tasks = ["flow", "vo", "eval"]
[simulate.a]
motion = "6dof"
duration_s = 0.3
[simulate.b]
motion = "rotation"
duration_s = 0.3
seed = 1
[config.vo]
max_events_per_window = 1500
[grid]
"vo.window_us" = [20000, 40000]
"""


def test_batch_on_a_two_node_cluster(tmp_path, two_nodes):
    """2 simulated sequences x 2 configurations through --address HOST:PORT: every job done
    with its outputs, the jobs spread over both nodes; then a resumed run through the Ray
    client (ray://HOST:PORT) runs only the job whose status was removed."""
    address, client, nodes = two_nodes
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    out = tmp_path / "out"
    t0 = time.monotonic()
    res = subprocess.run([*PCAFLOW, "batch", str(spec), "--out", str(out), "--address", address],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert "4 done, 0 failed, 0 skipped" in res.stderr, res.stderr
    with open(out / "report.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert sorted(r["sequence"] for r in rows) == ["a", "a", "b", "b"]
    used = set()
    for st_path in out.glob("*/*/status.json"):
        st = json.loads(st_path.read_text())
        assert st["status"] == "done", st
        for name in ("config.toml", "flow.npz", "traj.txt", "eval.json"):
            assert (st_path.parent / name).is_file(), st_path.parent / name
        used.add(st["metrics"]["node"])
    assert len(list(out.glob("*/*/status.json"))) == 4
    for r in rows:
        assert r["status"] == "done" and float(r["omega_err"]) < 0.2, r
    assert used == nodes, f"jobs ran on {used}, the cluster's nodes are {nodes}"
    print(f"two-node batch: {time.monotonic() - t0:.1f} s")
    # one job's status removed: a run through the Ray client runs that job only
    redo = sorted(out.glob("*/*/status.json"))[0]
    redo.unlink()
    res = subprocess.run([*PCAFLOW, "batch", str(spec), "--out", str(out), "--address", client],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "1 done, 0 failed, 3 skipped" in res.stderr, res.stderr
    assert "simulating" not in res.stderr
    assert json.loads(redo.read_text())["metrics"]["node"] in nodes


@pytest.mark.parametrize("form", ["127.0.0.1:{port}"])
def test_unreachable_address_is_one_line(tmp_path, form):
    """Nothing listens at the address: one line naming it, at once (ray.init would wait for
    minutes), before any simulation or job runs."""
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    address = form.format(port=_free_ports(1)[0])
    t0 = time.monotonic()
    res = subprocess.run([*PCAFLOW, "batch", str(spec), "--out", str(tmp_path / "out"),
                          "--address", address], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.count("\n") == 1, res.stderr
    assert f"--address {address}: cannot join the Ray cluster (nothing answers" in res.stderr
    assert time.monotonic() - t0 < 30
    assert not (tmp_path / "out" / "simulated").exists() and not (tmp_path / "out" / "a").exists()
