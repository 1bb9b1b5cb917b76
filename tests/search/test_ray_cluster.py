"""`autosynth search --executor ray --ray-address HOST:PORT` against a real Ray head
started with ``ray start --head`` on the loopback interface (nothing else is targeted):
a Ray worker is killed by PID mid-trial (PID from Ray's state API), the search still
records every trial exactly once, and the head is stopped with everything it started.

Every port the head opens is chosen free on 127.0.0.1 and its files live in a temporary
folder of its own, so the test does not collide with another Ray on the machine. The
head is stopped through its own process (``ray start --block`` ends what it started
when terminated) and its process group, not with ``ray stop``, which stops *every* Ray
on the machine, other users' included; the test then checks that no process of its
session is left.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from autosynth.paths import REPO_ROOT
from autosynth.search.journal import read_journal
from tests.support.common import BUNNY_SMALL

ray = pytest.importorskip("ray")

HOST = "127.0.0.1"
TOY = "tests.support.toy:fitness"
TRIALS = 8


def _free_ports(n: int) -> list[int]:
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind((HOST, 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def _free_range(width: int = 24) -> int:
    """First port of ``width`` consecutive ports free on the loopback interface."""
    import random

    g = random.Random(os.getpid())
    for _ in range(200):
        lo = g.randrange(20000, 60000 - width)
        try:
            socks = []
            for p in range(lo, lo + width):
                s = socket.socket()
                socks.append(s)
                s.bind((HOST, p))
            return lo
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port range")


def _session_pids(temp_dir: str) -> list[int]:
    """PIDs of live processes whose command line or environment names ``temp_dir``."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes()
            stat = (d / "stat").read_text()
        except OSError:
            continue
        if temp_dir.encode() in cmd and stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X"):
            out.append(int(d.name))
    return out


#: waits until the head's node is alive (state API, through the dashboard at argv[1])
WAIT_UP = """
import sys, time
from ray.util.state import list_nodes
deadline = time.time() + 120
while time.time() < deadline:
    try:
        if any(n.state == "ALIVE" for n in list_nodes(address=sys.argv[1], timeout=5)):
            sys.exit(0)
    except Exception:
        pass
    time.sleep(1)
sys.exit("the Ray head did not come up in 120 s")
"""

#: finds a running trial task with the state API, SIGKILLs its worker process, prints its PID
KILL_ONE = """
import os, signal, sys, time
from ray.util.state import list_tasks
deadline = time.time() + 180
while time.time() < deadline:
    try:
        tasks = list_tasks(address=sys.argv[1], filters=[("state", "=", "RUNNING")], timeout=5)
    except Exception:
        tasks = []
    pids = [t.worker_pid for t in tasks if t.func_or_class_name.endswith("execute_trial") and t.worker_pid]
    if pids:
        time.sleep(0.3)  # inside the trial, not at its first instruction
        os.kill(int(pids[0]), signal.SIGKILL)
        print(pids[0])
        sys.exit(0)
    time.sleep(0.2)
sys.exit("no running trial task seen in 180 s")
"""


def _env(token: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("AUTOSYNTH_DEBUG", "RAY_ADDRESS")}
    # the Ray workers import autosynth too: the same sources as this test
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT / "src"), *filter(None, [env.get("PYTHONPATH")])])
    # Ray's token authentication (on by default): one token for this head, its driver and probes
    env.update(RAY_USAGE_STATS_ENABLED="0", OMP_NUM_THREADS="1", RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=token)
    return env


@pytest.fixture
def ray_head():
    """A Ray head on 127.0.0.1 with 2 CPUs: yields (GCS address, dashboard URL, environment)."""
    import secrets

    env = _env(secrets.token_hex(32))
    temp_dir = tempfile.mkdtemp(prefix="asray", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    gcs, dash, client, nm, om, agent, agent_grpc, metrics, rt_env = _free_ports(9)
    lo = _free_range()
    ray_bin = Path(sys.executable).with_name("ray")
    cmd = [str(ray_bin), "start", "--head", "--block", f"--port={gcs}", "--num-cpus=2", "--num-gpus=0",
           f"--node-ip-address={HOST}", f"--dashboard-host={HOST}", f"--dashboard-port={dash}",
           "--include-dashboard=true", f"--ray-client-server-port={client}", f"--node-manager-port={nm}",
           f"--object-manager-port={om}", f"--dashboard-agent-listen-port={agent}",
           f"--dashboard-agent-grpc-port={agent_grpc}", f"--metrics-export-port={metrics}",
           f"--runtime-env-agent-port={rt_env}", f"--min-worker-port={lo}", f"--max-worker-port={lo + 23}",
           f"--temp-dir={temp_dir}", "--disable-usage-stats"]
    log = open(Path(temp_dir) / "ray-start.log", "w")
    head = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    url = f"http://{HOST}:{dash}"
    try:
        up = subprocess.run([sys.executable, "-c", WAIT_UP, url], env=env, capture_output=True, text=True,
                            timeout=180)
        assert head.poll() is None and up.returncode == 0, (
            up.stderr[-2000:] + (Path(temp_dir) / "ray-start.log").read_text()[-3000:])
        yield f"{HOST}:{gcs}", url, env
    finally:
        # stop the head: `ray start --block` stops what it started on SIGTERM; then the group
        if head.poll() is None:
            head.send_signal(signal.SIGTERM)
            try:
                head.wait(timeout=60)
            except subprocess.TimeoutExpired:
                pass
        try:
            os.killpg(head.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        head.wait(timeout=30)
        log.close()
        deadline = time.time() + 30
        while _session_pids(temp_dir) and time.time() < deadline:
            time.sleep(0.5)
        left = _session_pids(temp_dir)
        for pid in left:  # only processes of this head's session (its temp dir in their command line)
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        shutil.rmtree(temp_dir, ignore_errors=True)
        assert not left, f"processes of the Ray head survived its stop: {left}"


@pytest.mark.slow
@pytest.mark.ray
def test_search_on_a_ray_head_survives_a_killed_worker(tmp_path, ray_head):
    address, url, env = ray_head
    out = tmp_path / "run"
    # trials of about 4-8 s (toy fitness: chained SHA-256), so one is surely running when the
    # killer sees it: under load the Ray state API answers only every few seconds (with 1-2 s
    # trials a loaded machine finished the 8 trials before the killer saw one running)
    args = [sys.executable, "-m", "autosynth", "search", "--preset", "smoke", "--target", str(BUNNY_SMALL),
            "--fitness", TOY, "--set", "search.toy.work=6000000", "--trials", str(TRIALS), "--population", "4",
            "--executor", "ray", "--ray-address", address, "--workers", "2", "--seed", "3", "--out", str(out)]
    search = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                              start_new_session=True)
    try:
        killer = subprocess.run([sys.executable, "-c", KILL_ONE, url], env=env, capture_output=True, text=True,
                                timeout=240)
        stdout, stderr = search.communicate(timeout=300)
    finally:
        if search.poll() is None:
            os.killpg(search.pid, signal.SIGKILL)
            search.communicate()
    killed = int(killer.stdout.strip()) if killer.returncode == 0 else None
    assert killed is not None, f"no running trial task was killed\n{killer.stderr[-2000:]}\n{stderr[-3000:]}"
    assert search.returncode == 0, stderr[-3000:]
    recs = read_journal(out / "journal.jsonl").records
    trials = [r["trial"] for r in recs]
    assert sorted(trials) == list(range(len(recs))) and len(set(trials)) == len(trials), trials
    assert sum(r["kind"] != "reeval" for r in recs) == TRIALS
    assert all(r["status"] == "ok" for r in recs), [r["error"] for r in recs]
    # the killed attempt is recorded on its trial (retried: search.retries = 1 in smoke)
    died = [a for r in recs for a in r["attempts"]]
    assert len(died) == 1 and "Worker" in died[0]["error"], died
    assert (out / "best_policy.json").exists()
    # the head is still the one serving the trials: every worker ran on 127.0.0.1
    assert {r["worker"].rsplit(":", 1)[0] for r in recs} == {socket.gethostname()}
