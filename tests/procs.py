"""Helpers for process tests: free loopback ports, bounded process runs, guaranteed cleanup."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_ports(n: int, kind: int = socket.SOCK_STREAM) -> list[int]:
    """n distinct free ports on 127.0.0.1 (bound then released; the kernel will not hand them out
    again immediately)."""
    socks, ports = [], []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, kind)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in socks:
            s.close()
    return ports


@dataclass
class Stack:
    hil_port: int
    can_port: int
    gcs_port: int = 0
    gcs_bind_port: int = 0
    api_port: int = 0
    api_bind_port: int = 0
    procs: list[subprocess.Popen] = field(default_factory=list)
    #: The stack's own directory (the autopilot's home record); removed with the stack.
    state_dir: Path = field(default_factory=lambda: Path(tempfile.mkdtemp(prefix="evtol-stack-")))

    def start(self, module: str, *args: str, log: Path | None = None) -> subprocess.Popen:
        return self.spawn([sys.executable, "-m", module, *args], log=log)

    def spawn(self, argv: list[str], log: Path | None = None) -> subprocess.Popen:
        """Start any command in its own session (stopped with the stack), output to ``log`` or nowhere."""
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        out = open(log, "w") if log is not None else subprocess.DEVNULL  # noqa: SIM115
        p = subprocess.Popen(argv, cwd=REPO, env=env, stdout=out,
                             stderr=subprocess.STDOUT if log is not None else subprocess.DEVNULL,
                             start_new_session=True)
        self.procs.append(p)
        return p

    def plant(self, *args: str, log: Path | None = None) -> subprocess.Popen:
        return self.start("sitl.plant", "--hil-port", str(self.hil_port), "--can-port", str(self.can_port),
                          "--connect-timeout", "60", *args, log=log)

    def autopilot(self, *args: str, log: Path | None = None, gcs: bool = False) -> subprocess.Popen:
        extra = ["--no-gcs"]
        if gcs:
            extra = ["--gcs-port", str(self.gcs_port), "--gcs-bind-port", str(self.gcs_bind_port),
                     "--api-port", str(self.api_port), "--api-bind-port", str(self.api_bind_port)]
        if "--state-file" not in args and "--no-state-file" not in args:
            extra = [*extra, "--state-file", str(self.state_dir / "autopilot-home.json")]
        return self.start("autopilot", "--hil-port", str(self.hil_port), "--can-port", str(self.can_port),
                          *extra, *args, log=log)

    def stop_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + 10
        for p in self.procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)


@contextlib.contextmanager
def stack():
    """A Stack with fresh ports whose processes are always stopped at the end."""
    hil_port, can_port = free_ports(2)
    udp = free_ports(4, socket.SOCK_DGRAM)
    st = Stack(hil_port, can_port, udp[0], udp[1], udp[2], udp[3])
    try:
        yield st
    finally:
        st.stop_all()
        shutil.rmtree(st.state_dir, ignore_errors=True)


def wait(p: subprocess.Popen, timeout_s: float) -> int:
    """Wait for a process with a bound; kill it (and fail) if it overruns."""
    try:
        return p.wait(timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(5)
        raise AssertionError(f"{p.args} did not finish within {timeout_s} s") from None
