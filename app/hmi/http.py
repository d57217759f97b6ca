"""The screen's HTTP server: waitress, hardened so idle or slow clients cannot starve Abort.

Waitress serves each connection from one event loop and runs requests on a thread pool; a connection
costs no thread until it has sent a whole request. What it does not do by itself, and this server adds:

- at the connection limit it stops accepting, so 100 idle sockets lock everyone out (Abort included). Here
  a new connection at the limit evicts the connection that has been idle longest (one with no request
  being served), so idle sockets can never keep a new client out;
- its idle timeout counts any byte as activity, so a client trickling a header keeps its socket for ever.
  Here a connection must deliver a whole request within ``request_timeout_s`` of connecting or of its
  previous response, however it trickles;
- one client address may hold at most ``per_client_limit`` connections.

Abort has a second way in that no HTTP client can touch: ``app.abort_channel``.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time

from waitress import wasyncore
from waitress.channel import HTTPChannel
from waitress.server import TcpWSGIServer

CONNECTION_LIMIT = 64
PER_CLIENT_LIMIT = 32
REQUEST_TIMEOUT_S = 10.0
IDLE_TIMEOUT_S = 30  # a kept-alive connection with nothing to do (whole seconds: waitress's channel_timeout)
THREADS = 8
LOOP_S = 0.2
CLOSE_WAIT_S = 2.0  # for requests in flight when the server closes

log = logging.getLogger("tcpcal.hmi.http")


class _Channel(HTTPChannel):
    """A connection that remembers since when it owes the server a complete request."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.waiting_since = time.monotonic()

    def service(self):
        try:
            super().service()
        finally:
            self.waiting_since = time.monotonic()  # the next request's clock starts after this response

    def busy(self) -> bool:
        return bool(self.requests) or bool(self.total_outbufs_len)


class GuardedServer(TcpWSGIServer):
    channel_class = _Channel

    def __init__(self, application, *, request_timeout_s: float = REQUEST_TIMEOUT_S,
                 per_client_limit: int = PER_CLIENT_LIMIT, **kw):
        kw.setdefault("connection_limit", CONNECTION_LIMIT)
        kw.setdefault("channel_timeout", IDLE_TIMEOUT_S)
        kw.setdefault("cleanup_interval", 1)
        kw.setdefault("threads", THREADS)
        kw.setdefault("ident", "tcpcal")
        self.request_timeout_s = request_timeout_s
        self.per_client_limit = per_client_limit
        self.evicted = 0  # connections closed to make room or for being too slow (for tests and logs)
        self.stopping = threading.Event()  # set (from a signal handler, too) to end run()
        self.closed = False
        super().__init__(application, **kw)

    def close(self):
        """Stop the loop and the request threads before the sockets: a request still being served when the
        server closes must not find its wake-up pipe gone (waitress would print a traceback for it)."""
        self.stopping.set()
        self.closed = True
        self.task_dispatcher.shutdown(cancel_pending=True, timeout=CLOSE_WAIT_S)
        for ch in list(self.active_channels.values()):  # every client connection too, not only the listener
            with contextlib.suppress(OSError):
                ch.close()
        super().close()

    def pull_trigger(self):
        try:
            super().pull_trigger()
        except OSError:
            if not self.closed:
                raise  # a request that outlived close() has nobody left to wake: nothing to report

    def run(self):
        """The event loop, until ``stopping`` is set: a stop is noticed within LOOP_S, and no exception from a
        signal handler is ever raised inside a channel's handler (where waitress would swallow it)."""
        while not self.stopping.is_set():
            wasyncore.loop(timeout=LOOP_S, map=self._map, use_poll=self.adj.asyncore_use_poll, count=1)

    def readable(self):
        now = time.time()
        if now >= self.next_channel_cleanup:
            self.next_channel_cleanup = now + self.adj.cleanup_interval
            self.maintenance(now)
        return self.accepting  # never stop accepting: handle_accept makes room instead

    def maintenance(self, now):
        super().maintenance(now)
        cutoff = time.monotonic() - self.request_timeout_s
        for ch in list(self.active_channels.values()):
            if isinstance(ch, _Channel) and not ch.busy() and ch.waiting_since < cutoff and not ch.will_close:
                # closed by the loop on its next pass (closing it here, while the loop builds its select
                # lists, would hand select a dead descriptor)
                ch.will_close = True
                self.evicted += 1
                log.debug("closing connection from %s: no complete request in %g s", ch.addr, self.request_timeout_s)

    def handle_accept(self):
        try:
            pair = self.accept()
        except OSError:
            return
        if pair is None:
            return
        conn, addr = pair
        channels = [ch for ch in self.active_channels.values() if isinstance(ch, _Channel)]
        mine = [ch for ch in channels if ch.addr and ch.addr[0] == addr[0]]
        if len(mine) >= self.per_client_limit and not self._evict(mine):
            conn.close()
            return
        if len(channels) >= self.adj.connection_limit and not self._evict(channels):
            conn.close()  # every connection is being served: this one must retry
            return
        self.channel_class(self, conn, addr, self.adj, map=self._map)

    def _evict(self, channels: list[_Channel]) -> bool:
        idle = [ch for ch in channels if not ch.busy() and ch.connected]
        if not idle:
            return False
        self._drop(min(idle, key=lambda ch: ch.waiting_since), "evicted for a new connection")
        return True

    def _drop(self, ch: _Channel, why: str) -> None:
        self.evicted += 1
        log.debug("closing connection from %s: %s", ch.addr, why)
        ch.handle_close()


def make_server(app, host: str, port: int, **kw) -> GuardedServer:
    return GuardedServer(app, host=host, port=port, **kw)
