"""Decoding request bodies and encoding answers off the event loop, so /healthz and small requests
are answered while a large body is parsed.

Small bodies are handled inline (a thread hop costs more than they do); large protobuf bodies on
a thread (upb and numpy copy them in milliseconds); large JSON bodies in a worker process, since
json's C parser and encoder hold the GIL for a whole body (seconds for tens of MB of numbers), so
a thread would still stall the loop.
"""

from __future__ import annotations

import asyncio
import importlib
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from google.protobuf.message import Message

from flowdance_client import codec
from services.common.errors import ApiError

INLINE_BYTES = 64 * 2**10
# Rows of a tensor answer above which JSON encoding goes to the worker process.
INLINE_VALUES = 16 * 2**10
# How often the worker checks that the service that started it is still there.
PARENT_POLL_S = 0.5


def _exit_with(parent: int) -> None:
    """The worker's initializer: it ends once ``parent`` (the service) is gone. A service killed
    with SIGKILL never tells its pool to stop, and the worker (and its resource tracker) would live
    on, holding memory, through every restart."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(0)

    threading.Thread(target=watch, name="exit-with-service", daemon=True).start()


def _message(ref: tuple[str, str]) -> type[Message]:
    module, name = ref
    return getattr(importlib.import_module(module), name)


def _ref(message_cls: type[Message]) -> tuple[str, str]:
    return message_cls.__module__, message_cls.__name__


def _decode_in_worker(body: bytes, ref: tuple[str, str], media: str) -> dict[str, Any]:
    return codec.decode(body, _message(ref), media)


def _encode_in_worker(values: dict[str, Any], ref: tuple[str, str], media: str) -> bytes:
    return codec.encode(values, _message(ref), media)


def _size(values: dict[str, Any]) -> int:
    return sum(getattr(v, "size", 0) for v in values.values())


class Offload:
    """codec.decode / codec.encode for a service; ``start`` spawns the JSON worker process."""

    def __init__(self, workers: int = 1) -> None:
        self._workers = workers
        self._pool: ProcessPoolExecutor | None = None

    def start(self) -> None:
        """The pool; its process starts with the first large JSON body (~1 s, once)."""
        # spawn, not fork: the service process already runs threads (batchers, onnxruntime).
        self._pool = ProcessPoolExecutor(self._workers, mp_context=multiprocessing.get_context("spawn"), initializer=_exit_with, initargs=(os.getpid(),))

    def stop(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    async def in_worker(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` in the worker process (on a thread before ``start``), for work that holds
        the GIL; ``fn``, its arguments, result and exceptions must pickle."""
        if self._pool is None:
            return await asyncio.to_thread(fn, *args)
        try:
            return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)
        except BrokenProcessPool:
            # The worker died (e.g. out of memory on a huge body): a fresh one serves the next request.
            self.stop()
            self.start()
            raise ApiError(503, "the JSON worker process failed on this body; retry, or send protobuf", {"Retry-After": "1"}) from None

    async def decode(self, body: bytes, message_cls: type[Message], media: str) -> dict[str, Any]:
        """codec.decode: a malformed body is answered 400, a malformed field 422."""
        try:
            if len(body) <= INLINE_BYTES:
                return codec.decode(body, message_cls, media)
            if media == codec.PROTOBUF:
                return await asyncio.to_thread(codec.decode, body, message_cls, media)
            return await self.in_worker(_decode_in_worker, body, _ref(message_cls), media)
        except codec.MalformedBodyError as exc:
            raise ApiError(400, str(exc)) from None
        except codec.WireFormatError as exc:
            raise ApiError(422, str(exc)) from None

    async def encode(self, values: dict[str, Any], message_cls: type[Message], media: str) -> bytes:
        size = _size(values)
        if size <= INLINE_VALUES:
            return codec.encode(values, message_cls, media)
        if media == codec.PROTOBUF:
            return await asyncio.to_thread(codec.encode, values, message_cls, media)
        return await self.in_worker(_encode_in_worker, values, _ref(message_cls), media)
