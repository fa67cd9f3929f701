"""A real two-node Ray cluster on this machine's loopback, for the sweep tests: two ``ray start`` processes.

Ray 2.61 on Linux, measured: a node binds its ports to loopback only when its
address is literally 127.0.0.1 and RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0, but
``ray start --address=...`` (a second node) refuses to run with that setting,
and without it rewrites 127.0.0.1 (in --address and --node-ip-address) to the
machine's network address, where the head does not listen. So the head is
127.0.0.2 and the second node 127.0.0.3: loopback addresses Ray does not
rewrite. Ray then listens on all interfaces, as on a real cluster; token
authentication stays on (a fresh token in a temporary file, RAY_AUTH_TOKEN_PATH),
so nothing can join or submit without it, and ~/.ray is never touched.

Cleanup is by process id only: each ``ray start --block`` gets its own session,
is asked to stop (SIGTERM), and then its process group and every process below
it (Ray's workers put themselves in process groups of their own) are killed.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from conftest import SRC

HEAD_IP, NODE_IP = "127.0.0.2", "127.0.0.3"
RAY = str(Path(sys.executable).with_name("ray"))


def _free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class LocalCluster:
    """``ray start --head`` plus one ``ray start --address`` node, one CPU each."""

    def __init__(self) -> None:
        # Short: Ray's unix socket paths live under it (108-byte limit).
        self.root = Path(tempfile.mkdtemp(prefix="d2cray-", dir="/tmp"))
        self.token = self.root / "token"
        self.token.write_text(secrets.token_hex(32))
        self.token.chmod(0o600)
        self.port = _free_port(HEAD_IP)
        self.address = f"{HEAD_IP}:{self.port}"
        self.procs: list[subprocess.Popen] = []

    def env(self) -> dict[str, str]:
        """What every process of the cluster and every driver needs."""
        env = dict(os.environ)
        env["RAY_AUTH_TOKEN_PATH"] = str(self.token)
        env["RAY_USAGE_STATS_ENABLED"] = "0"
        env["RAY_memory_monitor_refresh_ms"] = "0"  # as d2c sweep does locally (docs/sweep.md)
        env["RAY_TMPDIR"] = str(self.root)  # drivers too: nothing in /tmp/ray
        env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")  # the workers import this checkout
        env["MUJOCO_GL"] = "egl"
        env.pop("RAY_ADDRESS", None)
        env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)
        env.pop("D2C_DEBUG", None)
        return env

    def _start(self, args: list[str], log: str) -> None:
        with open(self.root / log, "w") as f:
            self.procs.append(subprocess.Popen([RAY, "start", "--block", "--num-cpus=1", "--disable-usage-stats",
                                                f"--dashboard-agent-listen-port={_free_port('127.0.0.1')}", *args],
                                               env=self.env(), stdout=f, stderr=subprocess.STDOUT,
                                               start_new_session=True))

    def start(self, timeout: float = 90.0) -> "LocalCluster":
        self._start(["--head", f"--node-ip-address={HEAD_IP}", f"--port={self.port}", f"--temp-dir={self.root}/h",
                     "--include-dashboard=false", f"--dashboard-port={_free_port('127.0.0.1')}"], "head.log")
        self._wait_for("Ray runtime started", "head.log", timeout)
        self._start([f"--address={self.address}", f"--node-ip-address={NODE_IP}"], "node.log")
        self._wait_for("Ray runtime started", "node.log", timeout)
        return self

    def _wait_for(self, text: str, log: str, timeout: float) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if text in (self.root / log).read_text():
                return
            if any(p.poll() is not None for p in self.procs):
                break
            time.sleep(0.2)
        raise RuntimeError(f"ray start did not come up: {(self.root / log).read_text()[-2000:]}")

    def _descendants(self) -> list[int]:
        """Every process below our ``ray start`` processes (from /proc/*/stat, as ps reads it)."""
        children: dict[int, list[int]] = {}
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    ppid = int((d / "stat").read_text().rpartition(")")[2].split()[1])
                except (OSError, ValueError, IndexError):
                    continue
                children.setdefault(ppid, []).append(int(d.name))
        found, todo = [], [p.pid for p in self.procs]
        while todo:
            pid = todo.pop()
            for c in children.get(pid, []):
                found.append(c)
                todo.append(c)
        return found

    def stop(self) -> None:
        tree = self._descendants()  # now: once a raylet is gone its workers are orphans
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        end = time.monotonic() + 15
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            p.wait()
        for pid in tree:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        shutil.rmtree(self.root, ignore_errors=True)
