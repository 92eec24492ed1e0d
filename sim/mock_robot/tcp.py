"""A small threaded TCP server base: one accept thread, one thread per connection."""

from __future__ import annotations

import abc
import contextlib
import logging
import socket
import threading
import time

_log = logging.getLogger(__name__)


class ThreadedTCPServer(abc.ABC):
    """Bind ``host:port`` (0 picks a free port), accept, serve each client in a thread.

    At most ``max_clients`` connections are served. A new client is never turned away:
    when all slots are taken, the connection that has been quiet longest (nothing
    received from it, and :meth:`busy` not true of it) is closed to make room, so that
    idle connections cannot lock out a client or the out-of-band stop.
    """

    name = "tcp"

    def __init__(self, host: str = "127.0.0.1", port: int = 0, max_clients: int = 16):
        self.host = host
        self.requested_port = port
        self.max_clients = max_clients
        self._listener: socket.socket | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._clients: dict[socket.socket, float] = {}  # socket -> when it last sent [monotonic s]
        self._clients_lock = threading.Lock()
        #: connections closed to make room for a new client
        self.evicted = 0

    @property
    def port(self) -> int:
        """The bound port (after :meth:`start`)."""
        if self._listener is None:
            raise RuntimeError(f"{self.name} server not started")
        return int(self._listener.getsockname()[1])

    def start(self) -> None:
        """Bind and start accepting."""
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((self.host, self.requested_port))
        listener.listen(8)
        listener.settimeout(0.1)
        self._listener = listener
        thread = threading.Thread(target=self._accept_loop, name=f"{self.name}-accept", daemon=True)
        thread.start()
        self._threads.append(thread)
        _log.info("%s server listening on %s:%d", self.name, self.host, self.port)

    def stop(self) -> None:
        """Stop accepting, close every connection, join the threads."""
        self._stop.set()
        with self._clients_lock:
            clients = list(self._clients)
        for sock in clients:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        for thread in self._threads:
            thread.join(timeout=2.0)
        if self._listener is not None:
            self._listener.close()

    @property
    def stopping(self) -> bool:
        """Whether :meth:`stop` was called."""
        return self._stop.is_set()

    def _accept_loop(self) -> None:
        assert self._listener is not None
        while not self._stop.is_set():
            try:
                sock, addr = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with self._clients_lock:
                if len(self._clients) >= self.max_clients:
                    self._evict_quietest(addr)
                self._clients[sock] = time.monotonic()
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(0.1)
            thread = threading.Thread(
                target=self._serve_and_close,
                args=(sock, addr),
                name=f"{self.name}-client",
                daemon=True,
            )
            thread.start()
            self._threads = [t for t in self._threads if t.is_alive()]
            self._threads.append(thread)

    def _evict_quietest(self, addr: tuple[str, int]) -> None:
        # called with the clients lock held
        candidates = [(t, sock) for sock, t in self._clients.items() if not self.busy(sock)]
        if not candidates:
            candidates = [(t, sock) for sock, t in self._clients.items()]
        quiet_since, victim = min(candidates, key=lambda c: c[0])
        _log.warning(
            "%s: %d clients: closing the one quiet for %.1f s to make room for %s:%d",
            self.name, len(self._clients), time.monotonic() - quiet_since, addr[0], addr[1],
        )
        del self._clients[victim]
        self.evicted += 1
        with contextlib.suppress(OSError):
            victim.shutdown(socket.SHUT_RDWR)

    def busy(self, sock: socket.socket) -> bool:
        """Whether a client counts as active although it sends nothing (a stream it reads)."""
        return False

    def _serve_and_close(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        try:
            self.serve(sock, addr)
        except OSError as error:
            _log.info("%s: client %s:%d gone: %s", self.name, addr[0], addr[1], error)
        except Exception:
            _log.exception("%s: client %s:%d handler failed", self.name, addr[0], addr[1])
        finally:
            with self._clients_lock:
                self._clients.pop(sock, None)
            with contextlib.suppress(OSError):
                sock.close()

    def recv(self, sock: socket.socket) -> bytes | None:
        """Receive what is there; b'' when the peer closed, None on a timeout."""
        try:
            data = sock.recv(65536)
        except TimeoutError:
            return None
        if data:
            with self._clients_lock:
                if sock in self._clients:
                    self._clients[sock] = time.monotonic()
        return data

    @abc.abstractmethod
    def serve(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        """Serve one client until it leaves or the server stops."""
