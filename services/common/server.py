"""Run a service app with uvicorn on a background thread: to embed a service in a training
script or notebook, and for tests that need a real server on loopback."""

from __future__ import annotations

import socket
import threading
import time

import uvicorn
from fastapi import FastAPI

START_TIMEOUT_S = 60.0


class ServerThread:
    """``with ServerThread(app) as server: server.url`` serves ``app`` on 127.0.0.1 (a free port
    unless ``port`` is given) until the block ends."""

    def __init__(self, app: FastAPI, host: str = "127.0.0.1", port: int = 0, log_level: str = "warning", ws_max_size: int = 16 * 2**20) -> None:
        """``ws_max_size``: the largest WebSocket message, bytes (a larger one closes the connection with 1009)."""
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._socket.bind((host, port))
        self.host, self.port = self._socket.getsockname()[:2]
        self.url = f"http://{self.host}:{self.port}"
        self._server = uvicorn.Server(uvicorn.Config(app, log_level=log_level, lifespan="on", ws_max_size=ws_max_size))
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self._socket]}, name=f"uvicorn-{self.port}", daemon=True)

    def start(self) -> "ServerThread":
        self._thread.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self._server.started:
            if not self._thread.is_alive():
                raise RuntimeError(f"the server on {self.url} failed to start (see its log)")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the server on {self.url} did not start within {START_TIMEOUT_S:g} s")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        self._server.should_exit = True
        self._thread.join()
        self._socket.close()

    def __enter__(self) -> "ServerThread":
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()
