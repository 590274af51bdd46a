"""A real Ray cluster for the tests: a head node and a worker node, each a ``ray start --block``
process of its own, in a network namespace that has nothing but its loopback interface.

Ray's GCS and raylets listen on every interface and advertise the machine's own address,
whatever ``--node-ip-address`` says; inside a namespace whose only interface is ``lo``, all of
it (the nodes, the driver, the workers) can only speak over 127.0.0.1, as the project's network
tests must. Commands run in the namespace through ``nsenter``; the processes themselves are
ordinary children of the test process, so they can be signalled and killed like any other.

Needs ``unshare``/``nsenter`` (util-linux) and the right to make a network namespace: root, or
unprivileged user namespaces (then the namespace is entered as its mapped root).
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

VENV_BIN = Path(sys.executable).parent
HEAD_PORT = 6379
FAST_FAILURE_DETECTION = {"RAY_health_check_initial_delay_ms": "1000", "RAY_health_check_period_ms": "500",
                          "RAY_health_check_timeout_ms": "500", "RAY_health_check_failure_threshold": "3"}  # fmt: skip
"""Ray system settings (read from the environment by every node): a killed node is declared dead
in about 2 s instead of Ray's default 15-30 s, so a test of the retries does not wait for it."""

LOOPBACK_UP = """
import fcntl, socket, struct
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
req = struct.pack("16sH", b"lo", 0)
flags = struct.unpack("16sH", fcntl.ioctl(s, 0x8913, req))[1]  # SIOCGIFFLAGS
fcntl.ioctl(s, 0x8914, struct.pack("16sH", b"lo", flags | 1))  # SIOCSIFFLAGS, IFF_UP
"""


class LoopbackRayCluster:
    """``start()`` a head and ``workers`` worker nodes of ``cpus_per_node`` CPUs; ``stop()`` ends them all."""

    def __init__(self, cpus_per_node: int = 1, workers: int = 1) -> None:
        self.cpus_per_node, self.n_workers = cpus_per_node, workers
        self.root = Path(tempfile.mkdtemp(prefix="avsi-ray-", dir="/tmp"))  # short: Ray's socket paths are limited
        self.token = self.root / "auth_token"
        self.token.write_text(secrets.token_hex(32))
        self.variables = {"RAY_AUTH_TOKEN_PATH": str(self.token), "RAY_USAGE_STATS_ENABLED": "0",
                          **FAST_FAILURE_DETECTION}  # fmt: skip
        self.address = f"127.0.0.1:{HEAD_PORT}"
        self._holder: subprocess.Popen | None = None
        self.head: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []

    # ------------------------------------------------------------------ namespace
    def _enter(self) -> list[str]:
        assert self._holder is not None
        user = [] if os.geteuid() == 0 else ["--user", "--preserve-credentials"]
        return ["nsenter", "--target", str(self._holder.pid), "--net", *user, "--"]

    def _make_namespace(self) -> None:
        unshare = ["unshare", "--net"] if os.geteuid() == 0 else ["unshare", "--user", "--map-root-user", "--net"]
        if shutil.which("unshare") is None or shutil.which("nsenter") is None:
            raise RuntimeError("the Ray tests need unshare and nsenter (util-linux)")
        self._holder = subprocess.Popen([*unshare, "sleep", "infinity"], start_new_session=True)
        deadline = time.monotonic() + 10.0
        while os.readlink(f"/proc/{self._holder.pid}/ns/net") == os.readlink("/proc/self/ns/net"):
            if self._holder.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("could not make a network namespace (unshare --net); run the tests as root "
                                   "or allow unprivileged user namespaces")  # fmt: skip
            time.sleep(0.02)
        subprocess.run([*self._enter(), sys.executable, "-c", LOOPBACK_UP], check=True)

    # ------------------------------------------------------------------ commands
    @property
    def env(self) -> dict[str, str]:
        """This process's environment now (a test's monkeypatched variables too) and the cluster's token."""
        return {**os.environ, "PATH": f"{VENV_BIN}:{os.environ.get('PATH', '')}", **self.variables}

    def popen(self, cmd: list[str], **kwargs) -> subprocess.Popen:
        """Start ``cmd`` in the namespace with the cluster's token (its own session, for killpg)."""
        kwargs.setdefault("env", self.env)
        return subprocess.Popen([*self._enter(), *cmd], start_new_session=True, **kwargs)

    def run(self, cmd: list[str], timeout: float = 300.0, **kwargs) -> subprocess.CompletedProcess:
        """Run ``cmd`` in the namespace to its end; stdout and stderr captured as text."""
        kwargs.setdefault("env", self.env)
        return subprocess.run([*self._enter(), *cmd], capture_output=True, text=True, timeout=timeout, **kwargs)

    def python(self, code: str, timeout: float = 60.0) -> str:
        """Run Python ``code`` in the namespace, connected to nothing; its stdout (it must succeed)."""
        out = self.run([sys.executable, "-c", code], timeout=timeout)
        assert out.returncode == 0, out.stderr[-3000:]
        return out.stdout

    # ------------------------------------------------------------------ nodes
    def _ray_start(self, *args: str, log: str) -> subprocess.Popen:
        cmd = [str(VENV_BIN / "ray"), "start", "--num-cpus", str(self.cpus_per_node), "--disable-usage-stats",
               "--block", *args]  # fmt: skip
        # The nodes' tasks sign run files with a key of their own, as another machine's would.
        env = {**self.env, "AVSI_GYM_KEY_FILE": str(self.root / "node-signing.key")}
        return self.popen(cmd, env=env, stdout=open(self.root / log, "wb"), stderr=subprocess.STDOUT)

    def alive_nodes(self) -> int:
        code = (f"import logging, ray; ray.init(address={self.address!r}, logging_level=logging.ERROR, "
                "log_to_driver=False); print(sum(n['Alive'] for n in ray.nodes()))")  # fmt: skip
        return int(self.python(code).strip().splitlines()[-1])

    def wait_for_nodes(self, n: int, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while (alive := self.alive_nodes()) != n:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{alive} Ray nodes alive after {timeout:.0f} s, expected {n}; logs in {self.root}")
            time.sleep(0.5)

    def add_worker(self) -> subprocess.Popen:
        proc = self._ray_start("--address", self.address, log=f"worker{len(self.workers)}.log")
        self.workers.append(proc)
        return proc

    def start(self) -> "LoopbackRayCluster":
        self._make_namespace()
        self.head = self._ray_start("--head", "--port", str(HEAD_PORT), "--include-dashboard=false",
                                    "--temp-dir", str(self.root / "session"), log="head.log")  # fmt: skip
        for _ in range(self.n_workers):
            self.add_worker()
        self.wait_for_nodes(1 + self.n_workers)
        return self

    def kill_worker(self, proc: subprocess.Popen) -> None:
        """SIGKILL a worker node, its raylet and the worker processes running its tasks, at once."""
        _kill_session_leftovers(proc.pid)
        proc.wait(10.0)
        self.workers.remove(proc)

    def stop(self) -> None:
        """Kill every node at once: a graceful ``ray stop`` drains for up to 30 s, and would stop
        every Ray of this machine's user, not only this cluster's."""
        for proc in [*self.workers, *([self.head] if self.head else [])]:
            _kill_session_leftovers(proc.pid)
            proc.wait(10.0)
        if self._holder is not None:
            os.killpg(self._holder.pid, signal.SIGKILL)
            self._holder.wait(5.0)
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> "LoopbackRayCluster":
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _kill_session_leftovers(session: int) -> None:
    """SIGKILL whatever still runs in process session ``session`` (Ray's workers outlive a raylet briefly)."""
    try:
        os.killpg(session, signal.SIGKILL)
    except ProcessLookupError:
        pass
    for pid in _pids_in_session(session):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def _pids_in_session(session: int) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == session:  # field 6 of /proc/PID/stat: the session id
            pids.append(int(entry.name))
    return pids
