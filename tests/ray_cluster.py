"""Helpers for the Ray tests: a loopback-only guard, the test cluster's environment, and a
two-node cluster of two ``ray start`` processes on 127.0.0.1 (one CPU each).

Ray is started **only inside a network namespace that has nothing but loopback** (``.ci/run``
runs ``unshare -n sh -c 'ip link set lo up; python -m pytest -q -m ray'``): :func:`loopback_reason`
gives the reason to skip anywhere else, so a Ray test never advertises or binds the machine's
other interfaces. Every node gets ``--node-ip-address=127.0.0.1``.

Authentication: the test cluster keeps Ray's token authentication on (``RAY_AUTH_MODE=token``,
the current default) with a throwaway token written to a temporary file that
``RAY_AUTH_TOKEN_PATH`` names, for the nodes and the driver alike; no dashboard, no usage stats.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

__all__ = ["RayCluster", "free_port", "loopback_reason", "ray_env", "start_cluster"]


def loopback_reason() -> str | None:
    """None inside a network namespace whose only interface is ``lo`` (up); else why to skip."""
    try:
        names = sorted(name for _, name in socket.if_nameindex())
    except OSError as err:  # pragma: no cover
        return f"cannot list the network interfaces ({err})"
    others = [n for n in names if n != "lo"]
    if others:
        return (
            f"Ray tests run only in a loopback-only network namespace; interfaces {', '.join(others)} are "
            "present (run: unshare -n sh -c 'ip link set lo up; python -m pytest -q -m ray')"
        )
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
    except OSError:
        return "loopback is down in this namespace (run 'ip link set lo up' first)"
    return None


def free_port() -> int:
    """A free TCP port on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


_ENV: dict[str, str] = {}


def ray_env() -> dict[str, str]:
    """The environment variables of the test cluster (nodes and driver), also set in ``os.environ``:
    token authentication (``RAY_AUTH_MODE=token``) with one throwaway token per test process in a
    private temporary file (``RAY_AUTH_TOKEN_PATH``; Ray caches the token it first reads, so every
    cluster of the process uses this one), no usage stats, passive OpenMP waits."""
    if not _ENV:
        folder = Path(tempfile.mkdtemp(prefix="trajcert-ray-auth-"))
        token = folder / "auth_token"
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
        _ENV.update(
            RAY_AUTH_MODE="token",
            RAY_AUTH_TOKEN_PATH=str(token),
            RAY_USAGE_STATS_ENABLED="0",
            OMP_WAIT_POLICY="PASSIVE",
        )
    os.environ.update(_ENV)
    return dict(_ENV)


def _session_pids(sid: int) -> list[int]:
    """Processes of session ``sid`` (Ray's worker processes have their own process groups, but stay
    in the session of the ``ray start`` that started their node)."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) ": state ppid pgrp session
        if int(fields[3]) == sid:
            pids.append(int(entry))
    return pids


def _kill_session(sid: int, sig: int) -> None:
    for pid in _session_pids(sid):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, sig)


class RayCluster:
    """Two ``ray start --block`` processes on 127.0.0.1 (head and one worker node, one CPU each),
    each in its own session so that :meth:`kill_worker` can kill one node (its raylet and workers)."""

    def __init__(self, tmp: Path, cpus: tuple[int, ...] = (1, 1)) -> None:
        self.env = {**os.environ, **ray_env()}
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.nodes: list[subprocess.Popen[bytes]] = []
        self.logs = tmp
        ray_cli = str(Path(sys.executable).with_name("ray"))
        common = ["--node-ip-address=127.0.0.1", "--block", "--disable-usage-stats"]
        for i, n in enumerate(cpus):
            ports = [
                f"--dashboard-agent-listen-port={free_port()}",
                f"--metrics-export-port={free_port()}",
                f"--runtime-env-agent-port={free_port()}",
                f"--min-worker-port={20000 + 1000 * i}",
                f"--max-worker-port={20999 + 1000 * i}",
            ]
            role = (
                ["--head", f"--port={self.port}", "--include-dashboard=false"]
                if i == 0
                else [f"--address={self.address}"]
            )
            log = open(tmp / f"node{i}.log", "wb")  # noqa: SIM115 (kept open for the node's life)
            self.nodes.append(
                subprocess.Popen(
                    [ray_cli, "start", *role, f"--num-cpus={n}", *common, *ports],
                    env=self.env,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                )
            )
            if i == 0:
                self._wait_port()

    def _wait_port(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", self.port), timeout=1):
                return
            if self.nodes[0].poll() is not None:
                raise RuntimeError(f"ray head exited: {(self.logs / 'node0.log').read_text()[-2000:]}")
            time.sleep(0.2)
        raise RuntimeError("ray head did not open its port in time")

    def wait_cpus(self, ray: object, cpus: float, timeout: float = 90.0) -> None:
        """Wait until the connected cluster (``ray`` initialized with :attr:`address`) has ``cpus``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            alive = [n for n in ray.nodes() if n.get("Alive")]  # type: ignore[attr-defined]
            if sum(float(n["Resources"].get("CPU", 0)) for n in alive) >= cpus:
                return
            time.sleep(0.5)
        raise RuntimeError(f"the test cluster did not reach {cpus} CPUs in time")

    def kill_worker(self) -> None:
        """SIGKILL the worker node's whole session (``ray start``, raylet, its worker processes)."""
        node = self.nodes[1]
        _kill_session(node.pid, signal.SIGKILL)
        node.wait(timeout=30)

    def stop(self) -> None:
        """Stop both nodes (SIGTERM to each session, SIGKILL what is left)."""
        for node in reversed(self.nodes):
            if node.poll() is None:
                node.send_signal(signal.SIGTERM)  # ray start --block stops its node's processes
        for node in reversed(self.nodes):
            try:
                node.wait(timeout=20)
            except subprocess.TimeoutExpired:
                node.kill()
                node.wait(timeout=10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_session_pids(n.pid) for n in self.nodes):
            time.sleep(0.2)
        for node in self.nodes:  # whatever is left of a node's session
            _kill_session(node.pid, signal.SIGKILL)


@contextlib.contextmanager
def start_cluster(tmp: Path, cpus: tuple[int, ...] = (1, 1)) -> Iterator[RayCluster]:
    """A :class:`RayCluster`, stopped on exit."""
    cluster = RayCluster(tmp, cpus)
    try:
        yield cluster
    finally:
        cluster.stop()
