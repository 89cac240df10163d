"""``python -m services.<name>``: flags generated from a settings class, then uvicorn."""

from __future__ import annotations

import argparse
import gc
import json
import sys
import types
import typing
from collections.abc import Sequence
from pathlib import Path

import uvicorn
from pydantic import ValidationError

from services.common.settings import ENV_PREFIX, ServiceSettings


def json_object(text: str) -> dict:
    """A flag value that must be a JSON object."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not valid JSON ({exc}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object like '{{\"preset\": \"fast\"}}', got {text!r}")
    return value


def _flag_type(annotation: object):
    """The argparse ``type`` of a settings field (pydantic converts and checks the string further)."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType) and len(args) == 1:
        annotation = args[0]
    if typing.get_origin(annotation) is dict:
        return json_object
    return annotation if annotation in (int, float) else str


def parse_settings(settings_cls: type[ServiceSettings], prog: str, description: str, argv: Sequence[str] | None = None) -> ServiceSettings:
    """Settings from env vars, overridden by the flags given; exits with a message when invalid."""
    parser = argparse.ArgumentParser(
        prog=prog,
        description=description,
        epilog=f"Every flag can also be set as an environment variable {ENV_PREFIX}<NAME> "
        f"(e.g. --max-batch as {ENV_PREFIX}MAX_BATCH); flags win.",
    )
    for name, info in settings_cls.model_fields.items():
        flag = "--" + name.replace("_", "-")
        default = info.get_default(call_default_factory=True)
        shown = str(default) if isinstance(default, Path) else repr(default)
        help_text = f"{info.description} [env {ENV_PREFIX}{name.upper()}; default {shown}]"
        if typing.get_origin(info.annotation) is typing.Literal:
            parser.add_argument(flag, dest=name, choices=typing.get_args(info.annotation), default=argparse.SUPPRESS, help=help_text)
        else:
            parser.add_argument(flag, dest=name, type=_flag_type(info.annotation), default=argparse.SUPPRESS, help=help_text, metavar=name.upper())
    overrides = vars(parser.parse_args(argv))
    try:
        return settings_cls(**overrides)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'settings'}: {e['msg']}" for e in exc.errors())
        parser.exit(2, f"{prog}: error: invalid settings: {problems}\n")


def serve(app, settings: ServiceSettings) -> None:
    # Set here, not in create_app: it is process-wide, and tests embed apps in their own process.
    import torch

    torch.set_num_threads(settings.torch_threads)
    # A full collection walks the ~230k objects that torch, onnxruntime and librosa create on import:
    # ~180 ms during which the event loop answers nothing (the /healthz stalls under load). Frozen,
    # they are never walked again; only objects made while serving are.
    freeze_heap()
    # Warm-up makes ~160k more that live as long (numba compiling librosa's code, onnxruntime's
    # first runs): unfrozen, each full collection walked them for 50-90 ms, 8 times in 10 s at 4x
    # overload, and 503s and /healthz waited behind them. So they are frozen too, before ready.
    readiness = getattr(getattr(app, "state", None), "readiness", None)
    if readiness is not None:
        readiness.before_ready(freeze_heap)
    # A WebSocket message may be as large as a request body (uvicorn's own bound is 16 MiB).
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level, ws_max_size=settings.max_body_bytes)


def freeze_heap() -> None:
    """Collect, then move every object left out of the collector's reach: it never walks them again."""
    gc.collect()
    gc.freeze()


def fail(prog: str, message: str) -> typing.NoReturn:
    sys.stderr.write(f"{prog}: error: {message}\n")
    raise SystemExit(1)
