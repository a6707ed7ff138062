"""A real loopback HTTP receiver for webhook tests: a threaded http.server that records every
request (headers, body) and answers with scripted status codes."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


@dataclass
class Received:
    path: str
    headers: dict[str, str]
    body: bytes


@dataclass
class Receiver:
    """`statuses` are answered in order, the last one repeating; `redirect_to` makes 3xx
    answers carry a Location."""

    statuses: list[int]
    redirect_to: str = ""
    requests: list[Received] = field(default_factory=list)
    port: int = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/hook"

    def url_for(self, host: str) -> str:
        return f"http://{host}:{self.port}/hook"


@contextmanager
def webhook_receiver(statuses: list[int], redirect_to: str = "") -> Iterator[Receiver]:
    receiver = Receiver(list(statuses), redirect_to)
    lock = threading.Lock()

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self) -> None:
            body = self.rfile.read(int(self.headers.get("content-length", "0")))
            with lock:
                receiver.requests.append(Received(self.path, dict(self.headers), body))
                index = min(len(receiver.requests), len(receiver.statuses)) - 1
                code = receiver.statuses[index]
            self.send_response(code)
            if 300 <= code < 400 and receiver.redirect_to:
                self.send_header("Location", receiver.redirect_to)
            self.send_header("Content-Length", "0")
            self.end_headers()

        def log_message(self, *_args) -> None:  # keep test output quiet
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    receiver.port = server.server_address[1]
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield receiver
    finally:
        server.shutdown()
        server.server_close()
