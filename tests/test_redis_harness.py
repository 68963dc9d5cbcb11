"""Shared helpers of the Redis store tests: a real ``redis-server`` on a free loopback port
(the session fixture `redis_server`, and `RedisServer` for tests that need their own, e.g.
with persistence), a TCP proxy a test can cut to isolate one node from Redis, and
``python -m andon serve`` nodes as subprocesses. Other test_redis_* modules load it with
``pytest_plugins = ["test_redis_harness"]`` so that one server serves the whole session;
its own tests check the harness itself.

A missing ``redis-server`` fails these tests with a message saying what to install; they
never skip.
"""

from __future__ import annotations

import contextlib
import os
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from test_server_harness import free_port

ROOT = Path(__file__).resolve().parents[1]


def redis_server_binary() -> str:
    """The redis-server executable; a clear failure (not a skip) when it is missing."""
    path = shutil.which("redis-server")
    assert path is not None, (
        "redis-server not found on PATH: the Redis store tests need a real Redis "
        "(Debian: apt-get install redis-server)"
    )
    return path


def wait_for(
    predicate: Callable[[], Any], timeout_s: float, what: str, every_s: float = 0.05
) -> Any:
    """Poll `predicate` until it returns something truthy (returned), else fail naming `what`."""
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        last = predicate()
        if last:
            return last
        time.sleep(every_s)
    raise AssertionError(f"expected {what} within {timeout_s:g} s, last saw {last!r}")


def _ping(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5) as s:
            s.sendall(b"PING\r\n")
            return s.recv(16).startswith(b"+PONG")
    except OSError:
        return False


class RedisServer:
    """A redis-server of the test's own on 127.0.0.1 with its files in `folder`.

    persistent : appendonly yes with appendfsync always (an acknowledged write is on disk,
    as deploy/redis.conf should have it); else nothing is saved (``--save ""``).
    """

    def __init__(self, folder: Path, persistent: bool = False, port: int | None = None) -> None:
        self.folder = folder
        self.persistent = persistent
        self.port = port or free_port()
        self.proc: subprocess.Popen[bytes] | None = None
        folder.mkdir(parents=True, exist_ok=True)

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> RedisServer:
        args = [
            redis_server_binary(),
            "--port",
            str(self.port),
            "--bind",
            "127.0.0.1",
            "--dir",
            str(self.folder),
            "--save",
            "",
            "--daemonize",
            "no",
            "--logfile",
            str(self.folder / "redis.log"),
        ]
        if self.persistent:
            args += ["--appendonly", "yes", "--appendfsync", "always"]
        else:
            args += ["--appendonly", "no"]
        self.proc = subprocess.Popen(
            args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        try:
            wait_for(
                lambda: (
                    self.proc is not None and (self.proc.poll() is not None or _ping(self.port))
                ),
                10,
                "redis-server to answer PING",
            )
        except AssertionError:
            self.stop()
            raise
        assert self.proc.poll() is None, f"redis-server exited: {self.log_tail()}"
        return self

    def log_tail(self, n: int = 20) -> str:
        log = self.folder / "redis.log"
        return "\n".join(log.read_text(errors="replace").splitlines()[-n:]) if log.exists() else ""

    def kill(self) -> None:
        """SIGKILL (a crash: nothing flushed that was not already)."""
        self._end(signal.SIGKILL)

    def stop(self) -> None:
        """SIGTERM (a clean shutdown)."""
        self._end(signal.SIGTERM)

    def _end(self, sig: signal.Signals) -> None:
        proc, self.proc = self.proc, None
        if proc is None:
            return
        if proc.poll() is None:
            proc.send_signal(sig)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)

    def pause(self) -> None:
        """SIGSTOP: Redis stops answering but keeps its connections open."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGSTOP)

    def resume(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGCONT)

    def client(self) -> Any:
        """A redis-py client for checks (use as a context manager)."""
        import redis

        return redis.Redis.from_url(self.url, decode_responses=True, socket_timeout=5)


@pytest.fixture(scope="session")
def redis_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RedisServer]:
    """One redis-server for the session (no persistence); tests keep apart by key prefix."""
    server = RedisServer(tmp_path_factory.mktemp("redis")).start()
    try:
        yield server
    finally:
        server.kill()


@pytest.fixture
def prefix() -> str:
    """A key prefix of this test's own on the shared Redis."""
    return f"t{uuid.uuid4().hex[:10]}"


# -- a TCP proxy to cut one node off ------------------------------------------------------


class Proxy:
    """Forwards 127.0.0.1:`port` to 127.0.0.1:`target` in a thread of its own; `cut()`
    closes every connection and refuses new ones (accepted, then closed at once) until
    `restore()`. Use as a context manager."""

    def __init__(self, target: int) -> None:
        self.target = target
        self._listen = socket.socket()
        self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listen.bind(("127.0.0.1", 0))
        self._listen.listen(64)
        self._listen.setblocking(False)
        self.port: int = self._listen.getsockname()[1]
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listen, selectors.EVENT_READ, None)
        self._peers: dict[socket.socket, socket.socket] = {}
        self._cut = False
        self._stop = False
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="redis-proxy")
        self.accepted = 0

    def __enter__(self) -> Proxy:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def cut(self) -> None:
        with self._lock:
            self._cut = True

    def restore(self) -> None:
        with self._lock:
            self._cut = False

    def close(self) -> None:
        with self._lock:
            self._stop = True
        if self._thread.is_alive():
            self._thread.join(10)
        for s in list(self._peers):
            self._drop(s)
        self._sel.close()
        self._listen.close()

    def _drop(self, s: socket.socket) -> None:
        other = self._peers.pop(s, None)
        for x in (s, other):
            if x is None:
                continue
            self._peers.pop(x, None)
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(x)
            x.close()

    def _run(self) -> None:
        while True:
            with self._lock:
                stop, cut = self._stop, self._cut
            if stop:
                return
            if cut:
                for s in list(self._peers):
                    self._drop(s)
            for key, _ in self._sel.select(0.02):
                s = key.fileobj
                assert isinstance(s, socket.socket)
                if s is self._listen:
                    self._accept()
                    continue
                if s not in self._peers:
                    continue
                try:
                    data = s.recv(65536)
                except OSError:
                    data = b""
                if not data:
                    self._drop(s)
                    continue
                try:
                    self._peers[s].sendall(data)
                except OSError:
                    self._drop(s)

    def _accept(self) -> None:
        try:
            conn, _ = self._listen.accept()
        except OSError:
            return
        with self._lock:
            cut = self._cut
        if cut:
            conn.close()
            return
        try:
            up = socket.create_connection(("127.0.0.1", self.target), timeout=2)
        except OSError:
            conn.close()
            return
        self.accepted += 1
        for s in (conn, up):
            s.setblocking(True)
            s.settimeout(2)
        self._peers[conn] = up
        self._peers[up] = conn
        self._sel.register(conn, selectors.EVENT_READ, None)
        self._sel.register(up, selectors.EVENT_READ, None)


# -- service nodes as subprocesses ---------------------------------------------------------

# fast fault detection and reconnection for tests (defaults: 2 s, 1 s, 5 s)
NODE_ENV = {
    "ANDON_LOG_LEVEL": "warning",
    "ANDON_JPEG_THREADS": "1",
    "ANDON_STORE_TIMEOUT_S": "1",
    "ANDON_STORE_PING_S": "0.25",
    "ANDON_STORE_BACKOFF_MAX_S": "0.8",
    "ANDON_STORE_CONNECT_S": "10",
}


class Node:
    """One ``python -m andon serve --store redis://...`` process on a loopback port, its
    output in ``<log_dir>/<name>.log``."""

    def __init__(
        self,
        name: str,
        store_url: str,
        prefix: str,
        data_dir: Path,
        log_dir: Path,
        scene: Path | None = None,
    ) -> None:
        self.name = name
        self.store_url = store_url
        self.prefix = prefix
        self.data_dir = data_dir
        self.scene = scene
        self.port = free_port()
        self.log_path = log_dir / f"{name}.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self._log: Any = None
        self._terminated = False

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def start(self) -> Node:
        args = [
            sys.executable,
            "-m",
            "andon",
            "serve",
            "--store",
            self.store_url,
            "--data-dir",
            str(self.data_dir),
            "--port",
            str(self.port),
            "--renderer",
            "reference",
        ]
        if self.scene is not None:
            args += ["--scene", str(self.scene)]
        env = {
            **os.environ,
            **NODE_ENV,
            "PYTHONPATH": str(ROOT),
            "ANDON_STORE_PREFIX": self.prefix,
        }
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            args, cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=self._log, stderr=self._log
        )
        return self

    def log_tail(self, n: int = 30) -> str:
        if not self.log_path.exists():
            return ""
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])

    def health(self) -> dict[str, Any] | None:
        try:
            r = httpx.get(self.url + "/api/health", timeout=2.0)
        except httpx.TransportError:
            return None
        return dict(r.json()) if r.status_code == 200 else None

    def wait_ready(self, timeout_s: float = 40.0) -> dict[str, Any]:
        """Wait until the node answers health with status ok (its store reachable)."""

        def ready() -> dict[str, Any] | None:
            if self.proc is not None and self.proc.poll() is not None:
                raise AssertionError(
                    f"node {self.name} exited with {self.proc.returncode}:\n{self.log_tail()}"
                )
            h = self.health()
            return h if h is not None and h["status"] == "ok" else None

        try:
            result: dict[str, Any] = wait_for(ready, timeout_s, f"node {self.name} healthy", 0.1)
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n{self.log_tail()}") from None
        return result

    def client(self, **kw: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=15.0, **kw)

    def state(self) -> dict[str, Any]:
        with self.client() as c:
            return dict(c.get("/api/state").json())

    def kill(self) -> None:
        """SIGKILL, as a crash."""
        self._reap(signal.SIGKILL)

    def terminate(self) -> None:
        """Send SIGTERM without waiting (`stop` waits)."""
        if self.proc is not None and self.proc.poll() is None and not self._terminated:
            self.proc.send_signal(signal.SIGTERM)
            self._terminated = True

    def stop(self) -> None:
        """SIGTERM (uvicorn shuts down cleanly), SIGKILL after 15 s."""
        self.terminate()
        self._reap(None)

    def _reap(self, sig: signal.Signals | None) -> None:
        proc, self.proc = self.proc, None
        self._terminated = False
        try:
            if proc is not None:
                if proc.poll() is None and sig is not None:
                    proc.send_signal(sig)
                try:
                    proc.wait(15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(10)
        finally:
            if self._log is not None:
                self._log.close()
                self._log = None


@contextlib.contextmanager
def cluster(
    store_urls: list[str], prefix: str, shared: Path, scene: Path, log_dir: Path
) -> Iterator[list[Node]]:
    """One node per store URL on the shared data folder: the first imports `scene` and
    activates it, the others start together afterwards and join it. All are stopped at
    the end, whatever happened."""
    nodes = [
        Node(f"node{i}", url, prefix, shared, log_dir, scene if i == 0 else None)
        for i, url in enumerate(store_urls)
    ]
    try:
        nodes[0].start().wait_ready()
        for n in nodes[1:]:
            n.start()
        for n in nodes[1:]:
            n.wait_ready()
        yield nodes
    finally:
        for n in nodes:  # all shut down together
            n.terminate()
        for n in nodes:
            n.stop()


def metric(node: Node, name: str) -> float:
    """The value of an unlabelled Prometheus sample of `node`."""
    with node.client() as c:
        text = c.get("/metrics").text
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(f"expected metric {name} in /metrics, got none")


# -- the harness's own tests ---------------------------------------------------------------


def test_proxy_forwards_then_cuts_and_restores() -> None:
    echo = socket.socket()
    echo.bind(("127.0.0.1", 0))
    echo.listen(4)
    stop = threading.Event()

    def serve() -> None:
        echo.settimeout(0.1)
        while not stop.is_set():
            try:
                conn, _ = echo.accept()
            except OSError:
                continue
            with conn:
                conn.settimeout(2)
                with contextlib.suppress(OSError):
                    while data := conn.recv(1024):
                        conn.sendall(data)

    thread = threading.Thread(target=serve)
    thread.start()
    try:
        with Proxy(echo.getsockname()[1]) as proxy:
            with socket.create_connection(("127.0.0.1", proxy.port), timeout=2) as c:
                c.sendall(b"hello")
                assert c.recv(16) == b"hello"
                proxy.cut()
                c.settimeout(2)
                assert c.recv(16) == b"", "a cut closes open connections"
            with socket.create_connection(("127.0.0.1", proxy.port), timeout=2) as c:
                c.settimeout(2)
                assert c.recv(16) == b"", "a cut refuses new connections"
            proxy.restore()
            with socket.create_connection(("127.0.0.1", proxy.port), timeout=2) as c:
                c.sendall(b"again")
                assert c.recv(16) == b"again"
    finally:
        stop.set()
        thread.join(5)
        echo.close()


def test_a_missing_redis_server_fails_with_a_clear_message(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("PATH", "/nonexistent")
    with pytest.raises(AssertionError, match="apt-get install redis-server"):
        redis_server_binary()
