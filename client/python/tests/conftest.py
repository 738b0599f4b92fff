"""Shared fixtures: the repository root, the golden vectors and a real ``foresightd``."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Iterator, Optional

import pytest

from foresight_client import Client

REPO = Path(__file__).resolve().parents[3]
GOLDEN = REPO / "proto" / "tests" / "fixtures" / "golden.json"


def foresightd_path() -> Path:
    """``$FORESIGHTD``, else ``target/release/foresightd`` under the repository root."""
    p = os.environ.get("FORESIGHTD")
    return Path(p) if p else REPO / "target" / "release" / "foresightd"


def free_port() -> int:
    """A free loopback TCP port."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Daemon:
    """A ``foresightd`` child process on a free loopback port with its own data dir."""

    def __init__(self, config_toml: str, compute_threads: int = 1) -> None:
        bin_path = foresightd_path()
        if not bin_path.exists():
            pytest.fail(
                f"foresightd not found at {bin_path}: build it with "
                "`cargo build --release -p foresight-server --bin foresightd` or set FORESIGHTD"
            )
        self.bin = bin_path
        self.compute_threads = compute_threads
        self.dir = Path(tempfile.mkdtemp(prefix="foresight-py-"))
        self.data = self.dir / "data"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.config = self.dir / "foresightd.toml"
        self.config.write_text(config_toml)
        self.log = self.dir / "foresightd.log"
        self.proc: Optional[subprocess.Popen[bytes]] = None
        self.start()

    def start(self) -> None:
        """Starts the daemon process (on the same port and data dir as before)."""
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen(
                [
                    str(self.bin),
                    "--config",
                    str(self.config),
                    "--listen",
                    self.endpoint,
                    "--data-dir",
                    str(self.data),
                    "--compute-threads",
                    str(self.compute_threads),
                    "--log-level",
                    "warn,foresight_server=info",
                ],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
            )

    def kill(self) -> None:
        """SIGKILLs the daemon (a crash: nothing is flushed beyond what was fsynced)."""
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait()
            self.proc = None

    def client(self, timeout: float = 10.0) -> Client:
        """A client connected to this daemon, once the daemon answers."""
        c = Client.connect(self.endpoint, timeout=timeout, recovery=30.0)
        try:
            c.wait_for_daemon(20.0)
        except Exception:
            c.close()
            raise
        return c

    def stop_process(self) -> None:
        """SIGTERM (clean shutdown), then SIGKILL after 10 s."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None

    def stop(self) -> None:
        """Stops the daemon and removes its directory."""
        self.stop_process()
        shutil.rmtree(self.dir, ignore_errors=True)


PENDULUM_GT = """
[[agents]]
name = "pendulum"
env = "pendulum"
planner = { kind = "random_shooting", budget = 200, horizon = 20 }
"""


@pytest.fixture(scope="session")
def gt_daemon() -> Iterator[Daemon]:
    """A daemon hosting a ground-truth pendulum agent named ``pendulum``."""
    d = Daemon(PENDULUM_GT)
    yield d
    d.stop()


@pytest.fixture()
def client(gt_daemon: Daemon) -> Iterator[Client]:
    """A client of :func:`gt_daemon`."""
    c = gt_daemon.client()
    yield c
    c.close()


def wait_until(pred, timeout: float, every: float = 0.1) -> bool:  # type: ignore[no-untyped-def]
    """Polls ``pred`` until true or ``timeout`` seconds pass."""
    until = time.monotonic() + timeout
    while time.monotonic() < until:
        if pred():
            return True
        time.sleep(every)
    return bool(pred())
