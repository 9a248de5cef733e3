"""`cylindtrack serve` processes for the tests, and a TCP proxy that can lose
answers. The binary comes from $CYLINDTRACK_BIN (tests/python_package.rs
sets it to the one cargo built)."""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path
from typing import Dict, Optional

REPO = Path(__file__).resolve().parents[3]


def binary() -> str:
    path = os.environ.get("CYLINDTRACK_BIN")
    if not path:
        raise RuntimeError("set CYLINDTRACK_BIN to the cylindtrack binary (cargo test --test python_package does)")
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A server on a fixed gRPC port (so that a restart comes back where the
    client looks) with its own data directory."""

    def __init__(self, data_dir: Path, *, port: Optional[int] = None, env: Optional[Dict[str, str]] = None, config: Optional[Path] = None):
        self.data_dir = data_dir
        self.port = port or free_port()
        self.env = env or {}
        self.config = config
        self.proc: Optional[subprocess.Popen] = None
        self.log = data_dir.with_suffix(".log")
        #: The HTTP door's address, host:port (chosen by the server at each start).
        self.http_addr: Optional[str] = None

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    @property
    def http_base(self) -> str:
        """``http://host:port`` of the HTTP door (``https`` with TLS on)."""
        scheme = "https" if "CYLINDTRACK__TLS__CERT" in self.env else "http"
        return f"{scheme}://{self.http_addr}"

    def start(self) -> "Server":
        args = [binary(), "serve", "--grpc-addr", self.target, "--http-addr", "127.0.0.1:0", "--data-dir", str(self.data_dir)]
        if self.config:
            args += ["--config", str(self.config)]
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(
                args, stdout=subprocess.PIPE, stderr=log, stdin=subprocess.DEVNULL, env={**os.environ, **self.env}
            )
        line = self._first_line(30.0)
        if not line.startswith("cylindtrack serving "):
            self.kill()
            raise RuntimeError(f"serve did not start: {line!r}\n{self.log.read_text(errors='replace')}")
        # "cylindtrack serving grpc=HOST:PORT http=HOST:PORT"
        self.http_addr = dict(w.split("=", 1) for w in line.split() if "=" in w).get("http")
        # Keep draining stdout so that the server never blocks on it.
        threading.Thread(target=self.proc.stdout.read, daemon=True).start()
        return self

    def _first_line(self, timeout: float) -> str:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        return self.proc.stdout.readline().decode() if ready else ""

    def kill(self) -> None:
        """kill -9: no drain, no final checkpoint."""
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._release()

    def _release(self) -> None:
        if self.proc and self.proc.stdout:
            self.proc.stdout.close()

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.kill()
        self._release()

    def __enter__(self) -> "Server":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class LossyProxy:
    """Forwards TCP to a server. While `losing` is set it drops what the
    server sends, so a frame gets tracked but its answer never arrives;
    `cut()` then closes every connection, as a failing network would."""

    def __init__(self, upstream_port: int):
        self.upstream = ("127.0.0.1", upstream_port)
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen()
        self.port = self.listener.getsockname()[1]
        self.losing = threading.Event()
        self.connections = []
        self.lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            server = socket.create_connection(self.upstream)
            with self.lock:
                self.connections += [client, server]
            threading.Thread(target=self._pump, args=(client, server, False), daemon=True).start()
            threading.Thread(target=self._pump, args=(server, client, True), daemon=True).start()

    def _pump(self, source: socket.socket, sink: socket.socket, from_server: bool) -> None:
        try:
            while True:
                data = source.recv(65536)
                if not data:
                    break
                if from_server and self.losing.is_set():
                    continue
                sink.sendall(data)
        except OSError:
            pass
        finally:
            for s in (source, sink):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def cut(self) -> None:
        with self.lock:
            connections, self.connections = self.connections, []
        for s in connections:
            try:
                s.shutdown(socket.SHUT_RDWR)
                s.close()
            except OSError:
                pass
        self.losing.clear()

    def close(self) -> None:
        self.cut()
        self.listener.close()


def wait_until(predicate, timeout: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")
