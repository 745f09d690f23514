"""uvicorn's HTTP/1.1 protocol with a bound on request start: a connection whose request line
and headers are not complete within ``header_timeout_s`` of its opening (or of the end of the
previous response on a kept-alive connection) is answered 408 and closed. uvicorn has no such
timeout (shared/NOTES.md): clients sending headers a byte at a time (slowloris) held every
connection. Bodies have their own per-chunk idle timeout in the app (``service._upload``)."""

from __future__ import annotations

import asyncio
import logging

from uvicorn.protocols.http.h11_impl import H11Protocol

__all__ = ["header_timeout_protocol"]

log = logging.getLogger(__name__)

_TIMEOUT_RESPONSE = (
    b"HTTP/1.1 408 Request Timeout\r\ncontent-type: text/plain\r\ncontent-length: 38\r\n"
    b"connection: close\r\n\r\nrequest headers not complete in time\r\n"
)


class HeaderTimeoutProtocol(H11Protocol):
    """H11Protocol that closes connections slow to send a request's headers."""

    header_timeout_s = 10.0  # set per server by ``header_timeout_protocol``

    _header_timer: asyncio.TimerHandle | None = None
    _got_bytes = False

    def _arm(self) -> None:
        self._disarm()
        self._got_bytes = False
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._header_timeout)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self.transport.is_closing():
            return
        log.info("closing %s: request headers not complete in %.1f s", self.client,
                 self.header_timeout_s)  # fmt: skip
        if self._got_bytes:
            self.transport.write(_TIMEOUT_RESPONSE)
        self.transport.close()

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        self._got_bytes = self._got_bytes or bool(data)
        super().data_received(data)

    def handle_events(self) -> None:
        before = self.cycle
        super().handle_events()
        if self.cycle is not before:  # a request's headers are complete
            self._disarm()

    def on_response_complete(self) -> None:
        self._arm()  # the next request on this connection gets the same bound
        super().on_response_complete()


def header_timeout_protocol(header_timeout_s: float) -> type[HeaderTimeoutProtocol]:
    """The protocol class to give ``uvicorn.run(http=...)``."""
    return type("HeaderTimeoutProtocol", (HeaderTimeoutProtocol,),
                {"header_timeout_s": float(header_timeout_s)})  # fmt: skip
