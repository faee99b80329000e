"""Hosts on one machine: network namespaces joined by veth pairs to a bridge.

Each host is a network namespace with its own loopback and one interface ``eth0`` on a
private subnet; the bridge lives in a namespace of its own, so nothing is added to the
machine's own network. Processes run in a host with ``ip netns exec``. Names carry the
run's tag, so that runs side by side never meet; :meth:`Hosts.close` ends every process
started here and removes every namespace (the veth pairs go with them).

Needs root and ``ip`` (iproute2): :func:`unavailable` says why not, for a skip.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

#: the flexinv command of this environment
FLEXINV = str(Path(sys.executable).with_name("flexinv"))
#: prints the live replicas seen through the Zenoh routers given as arguments
LIST_REPLICAS = ("import sys; from flexinv.client.remote import ZenohClient\n"
                 "with ZenohClient(sys.argv[1:], mode='client', timeout=10) as zc:\n"
                 "    print(' '.join(zc.replicas(timeout=3)))")


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], check=check, capture_output=True, text=True,
                          timeout=30)


def unavailable() -> str | None:
    """Why namespaced hosts cannot be made here, or None if they can."""
    if shutil.which("ip") is None:
        return "no ip command (iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"fxprobe{secrets.token_hex(3)}"
    try:
        res = _ip("netns", "add", probe, check=False)
        if res.returncode != 0:
            return f"ip netns add failed: {res.stderr.strip()[:200]}"
    finally:
        _ip("netns", "del", probe, check=False)
    return None


class Hosts:
    """Namespaced hosts ``name -> address`` on one bridge (context manager).

    Parameters
    ----------
    names : sequence of str
        The hosts (short names: they go into interface names).
    subnet : str
        The first three octets of the hosts' /24 (a private range no host of the machine
        uses: the traffic stays between these namespaces).
    """

    def __init__(self, names, subnet: str = "10.231.7"):
        self.tag = f"fx{os.getpid() % 100000}{secrets.token_hex(2)}"
        self.names = list(names)
        self.address = {n: f"{subnet}.{k + 1}" for k, n in enumerate(self.names)}
        self.ns = {n: f"{self.tag}-{n}" for n in self.names}
        self.switch = f"{self.tag}-sw"
        self.procs: list[subprocess.Popen] = []
        self._made: list[str] = []

    def __enter__(self) -> Hosts:
        try:
            self._make()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _make(self) -> None:
        _ip("netns", "add", self.switch)
        self._made.append(self.switch)
        sw = ["-n", self.switch]
        _ip(*sw, "link", "add", "br0", "type", "bridge")
        _ip(*sw, "link", "set", "br0", "up")
        for k, name in enumerate(self.names):
            ns = self.ns[name]
            _ip("netns", "add", ns)
            self._made.append(ns)
            port = f"p{k}"
            # both ends are created inside their namespaces: the machine's own network
            # never sees them
            _ip(*sw, "link", "add", port, "type", "veth", "peer", "name", "eth0",
                "netns", ns)
            _ip(*sw, "link", "set", port, "master", "br0")
            _ip(*sw, "link", "set", port, "up")
            _ip("-n", ns, "addr", "add", f"{self.address[name]}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def popen(self, host: str, args: list[str], log: Path, **kw) -> subprocess.Popen:
        """Start ``args`` in ``host`` (stdout and stderr to ``log``)."""
        with open(log, "ab") as out:
            proc = subprocess.Popen(["ip", "netns", "exec", self.ns[host], *args],
                                    stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True, **kw)
        self.procs.append(proc)
        return proc

    def run(self, host: str, args: list[str], timeout: float,
            **kw) -> subprocess.CompletedProcess:
        """Run ``args`` in ``host`` to its end (output captured)."""
        return subprocess.run(["ip", "netns", "exec", self.ns[host], *args], timeout=timeout,
                              capture_output=True, text=True, **kw)

    def live_replicas(self, host: str, routers: list[str]) -> set[str]:
        """The replicas live through ``routers``, as seen from ``host``."""
        res = self.run(host, [sys.executable, "-c", LIST_REPLICAS, *routers], timeout=60)
        return set(res.stdout.split()) if res.returncode == 0 else set()

    def wait_replicas(self, host: str, routers: list[str], names: set[str],
                      timeout: float = 120.0) -> None:
        """Wait until exactly ``names`` are live (RuntimeError past ``timeout`` [s])."""
        deadline = time.monotonic() + timeout
        while (seen := self.live_replicas(host, routers)) != names:
            if time.monotonic() > deadline:
                raise RuntimeError(f"live replicas {seen}, expected {names}")
            time.sleep(0.5)

    def flexinv(self, host: str, args: list[str], log: Path) -> subprocess.Popen:
        """Start ``flexinv ARGS`` in ``host``."""
        return self.popen(host, [FLEXINV, *args], log)

    @staticmethod
    def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 30) -> None:
        """End a process of ours: ``sig`` to it alone (a service ends its own workers, or
        they die with it), ``SIGKILL`` to its whole group if it outlives ``timeout``."""
        if proc.poll() is None:
            try:
                os.kill(proc.pid, sig)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)

    def close(self) -> None:
        """End every process started here, then remove every namespace."""
        for proc in self.procs:
            self.stop(proc, timeout=10)
        for ns in reversed(self._made):
            # anything still running inside (a worker that outlived its service) first
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            deadline = time.monotonic() + 10
            while _ip("netns", "del", ns, check=False).returncode != 0 \
                    and time.monotonic() < deadline:
                time.sleep(0.1)
        self._made.clear()
