"""A blocking client of the planning service: one TCP connection, one request at a time."""

from __future__ import annotations

import json
import socket


class ServiceError(RuntimeError):
    """An ``{"ok": false}`` reply: ``code``, the server's message and the whole ``reply``
    (a refused ``place`` may carry a ``correction``)."""

    def __init__(self, code: str, message: str, reply: dict | None = None):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.reply = reply or {}


def parse_address(address: str, default_port: int = 7755) -> tuple[str, int]:
    host, _, port = address.rpartition(":")
    if not host:
        return address, default_port
    try:
        return host, int(port)
    except ValueError:
        raise ValueError(f"bad server address {address!r}; expected HOST:PORT") from None


class ServiceClient:
    def __init__(self, host: str = "127.0.0.1", port: int = 7755, token: str | None = None,
                 timeout: float = 30.0):
        self.token = token
        try:
            self.sock = socket.create_connection((host, port), timeout=timeout)
        except OSError as e:
            raise ConnectionError(f"cannot reach the planning service at {host}:{port}: "
                                  f"{e.strerror or e}") from None
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.file = self.sock.makefile("rb")

    def send_raw(self, data: bytes) -> dict:
        """Send bytes as they are (tests of malformed input) and read one reply line."""
        self.sock.sendall(data)
        line = self.file.readline()
        if not line:
            raise ConnectionError("the planning service closed the connection")
        return json.loads(line)

    def request(self, msg: dict) -> dict:
        if self.token is not None:
            msg = {**msg, "token": self.token}
        return self.send_raw(json.dumps(msg).encode() + b"\n")

    def call(self, op: str, **fields) -> dict:
        """``request`` raising :class:`ServiceError` on an error reply."""
        r = self.request({"op": op, **fields})
        if not r.get("ok"):
            raise ServiceError(r.get("code", "error"), r.get("error", "?"), r)
        return r

    def close(self) -> None:
        try:
            self.file.close()
            self.sock.close()
        except OSError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
