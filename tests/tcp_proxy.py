"""A small TCP proxy for outage tests: ``stop()`` is a server going away, ``start()`` its return.

    with TcpProxy(("127.0.0.1", 3306)) as proxy:     # listens on 127.0.0.1:<proxy.port>
        ...                                          # clients connect to proxy.port
        proxy.stop()   # closes the listener and cuts every open connection (clients see errors)
        proxy.start()  # listens again on the same port

Threads: one acceptor, two pumps per connection; all daemon threads, joined by stop().
"""

from __future__ import annotations

import contextlib
import socket
import threading
from types import TracebackType

#: Bytes read per recv in a pump.
CHUNK_BYTES = 65536
#: Seconds the acceptor blocks in accept() before re-checking for stop (keeps stop() prompt).
ACCEPT_POLL_S = 0.1


class TcpProxy:
    """Forward 127.0.0.1:<port> to ``target``; stop/start simulate an outage of the target."""

    def __init__(self, target: tuple[str, int], port: int = 0) -> None:
        self.target = target
        self.port = port
        self._listener: socket.socket | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._socks: list[socket.socket] = []
        self._lock = threading.Lock()
        self.connections = 0

    def start(self) -> None:
        if self._listener is not None:
            return
        ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        ls.bind(("127.0.0.1", self.port))
        ls.listen(16)
        ls.settimeout(ACCEPT_POLL_S)
        self.port = ls.getsockname()[1]
        self._listener = ls
        self._stop.clear()
        t = threading.Thread(target=self._accept_loop, name="tcp-proxy-accept", daemon=True)
        t.start()
        self._threads = [t]

    def stop(self) -> None:
        """Close the listener and every forwarded connection (hard: SO_LINGER 0 -> RST)."""
        self._stop.set()
        ls, self._listener = self._listener, None
        if ls is not None:
            ls.close()
        with self._lock:
            socks, self._socks = self._socks, []
        for s in socks:
            with contextlib.suppress(OSError):
                s.setsockopt(
                    socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00"
                )
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()
        for t in self._threads:
            t.join(timeout=2)
        self._threads = []

    def __enter__(self) -> TcpProxy:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def _accept_loop(self) -> None:
        ls = self._listener
        while not self._stop.is_set() and ls is not None:
            try:
                client, _ = ls.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            try:
                upstream = socket.create_connection(self.target, timeout=2)
            except OSError:
                client.close()
                continue
            upstream.settimeout(None)
            client.settimeout(None)
            with self._lock:
                if self._stop.is_set():
                    client.close()
                    upstream.close()
                    return
                self._socks += [client, upstream]
                self.connections += 1
            for a, b in ((client, upstream), (upstream, client)):
                t = threading.Thread(target=self._pump, args=(a, b), daemon=True)
                t.start()
                self._threads.append(t)

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while True:
                data = src.recv(CHUNK_BYTES)
                if not data:
                    break
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)
