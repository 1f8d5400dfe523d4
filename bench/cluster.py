"""A real Ray cluster on this one machine, as `ray start` makes one: a head and worker nodes
on 127.0.0.1, each with its own ports and temp folder, the worker nodes each in a mount
namespace of its own (`unshare -m`, root only) where the folders of `hidden` are empty tmpfs,
so they see none of the inputs, references and outputs: a cluster that shares no files.

    with LocalCluster(nodes=2, hidden=[data]) as c:
        subprocess.run(["meshfim", "repair", ..., "--address", c.address], env=c.env)

Used by the multi-node test and `bench/cluster_bench.py`.
"""
from __future__ import annotations

import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cmdline(pid: int) -> str:
    """A process's command line, arguments joined by spaces ('' when it is gone)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


KEEP_LOOPBACK = ("import sys, ray._private.services as s; s.resolve_ip_for_localhost = lambda h: h; "
                 "from ray.scripts.scripts import main; sys.argv[0] = 'ray'; main()")


def can_hide() -> bool:
    """Whether worker nodes can get a private mount namespace with a tmpfs here (tried)."""
    if shutil.which("unshare") is None or shutil.which("nsenter") is None or os.geteuid() != 0:
        return False
    with tempfile.TemporaryDirectory() as d:
        p = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c",
                            f"mount -t tmpfs none {d} && touch {d}/x"], capture_output=True, timeout=30)
        return p.returncode == 0 and not os.path.exists(os.path.join(d, "x"))


class LocalCluster:
    def __init__(self, nodes: int = 2, cpus: int = 1, hidden: list[Path] = ()):
        """A head and `nodes - 1` worker nodes of `cpus` CPUs each."""
        self.nodes, self.cpus, self.hidden = nodes, cpus, [Path(h) for h in hidden]
        self.root = Path(tempfile.mkdtemp(prefix="meshfim-cluster-"))
        self.ray = str(Path(sys.executable).with_name("ray"))
        token = self.root / "auth_token"
        token.write_text(os.urandom(16).hex())
        # a multi-node cluster must not set RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER (it refuses other
        # nodes); --node-ip-address keeps every node on loopback
        self.env = {k: v for k, v in os.environ.items() if k != "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"}
        self.env.update(RAY_AUTH_TOKEN_PATH=str(token), RAY_USAGE_STATS_ENABLED="0")
        self.port = _free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.node_dirs: list[Path] = []

    def _start(self, *args, temp: Path, hide: bool = False):
        # Ray turns --node-ip-address 127.0.0.1 into the machine's outward address unless
        # RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0, which in turn refuses worker nodes; on 127.0.0.1
        # its servers listen on loopback only.  So the head starts with it set, and a worker
        # node through `ray start` with that one conversion turned off (KEEP_LOOPBACK).
        start = [sys.executable, "-c", KEEP_LOOPBACK, "start"]
        cmd = [*start, *args, "--temp-dir", str(temp), "--node-ip-address", "127.0.0.1",
               "--num-cpus", str(self.cpus), "--disable-usage-stats"]
        if hide and self.hidden:
            mounts = " && ".join(f"mount -t tmpfs none {h}" for h in self.hidden)
            cmd = ["unshare", "-m", "--propagation", "private", "sh", "-c",
                   f"{mounts} && exec " + shlex.join(cmd)]
        env = dict(self.env, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0") if "--head" in args else self.env
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
        if p.returncode != 0:
            raise RuntimeError(f"ray start failed: {p.stderr.strip().splitlines()[-1:]}")

    def __enter__(self) -> "LocalCluster":
        try:
            self._start("--head", "--port", str(self.port), "--include-dashboard", "false",
                        temp=self.root / "head")
            for k in range(1, self.nodes):
                d = self.root / f"node{k}"
                self.node_dirs.append(d)
                self._start("--address", self.address, temp=d, hide=True)
            self._wait_for_nodes()
        except BaseException:
            self.__exit__()
            raise
        return self

    def _wait_for_nodes(self, timeout: float = 120.0):
        probe = ("import ray, sys; ray.init(address=sys.argv[1], log_to_driver=False); "
                 "print(sum(1 for n in ray.nodes() if n['Alive']))")
        deadline = time.time() + timeout
        while time.time() < deadline:
            p = subprocess.run([sys.executable, "-c", probe, self.address], capture_output=True, text=True,
                               env=dict(self.env, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0"), timeout=120)
            if p.returncode == 0 and p.stdout.strip().splitlines()[-1:] == [str(self.nodes)]:
                return
            time.sleep(1.0)
        raise RuntimeError(f"the cluster did not reach {self.nodes} nodes")

    def raylets(self, node: int) -> list[int]:
        """The raylet process ids of worker node `node` (1-based)."""
        d = str(self.node_dirs[node - 1])
        return [p for p in map(int, filter(str.isdigit, os.listdir("/proc")))
                if cmdline(p).split(" ")[0].endswith("raylet") and d in cmdline(p)]

    def kill_node(self, node: int) -> int:
        """SIGKILL the raylet of worker node `node`; its process id."""
        pid = self.raylets(node)[0]
        os.kill(pid, signal.SIGKILL)
        return pid

    def processes(self) -> list[int]:
        """Every process of this cluster: each names its temp folder on its command line or
        holds a file open in it (its logs).  Never `ray stop`: it stops every Ray on the machine."""
        root = str(self.root)
        out = []
        for pid in map(int, filter(str.isdigit, os.listdir("/proc"))):
            if pid == os.getpid():
                continue
            if root in cmdline(pid):
                out.append(pid)
                continue
            try:
                if any(os.readlink(f"/proc/{pid}/fd/{fd}").startswith(root) for fd in os.listdir(f"/proc/{pid}/fd")):
                    out.append(pid)
            except OSError:
                pass
        return out

    def __exit__(self, *exc):
        for pid in self.processes():
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        shutil.rmtree(self.root, ignore_errors=True)
