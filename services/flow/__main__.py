"""python -m services.flow: serve POST /flow (port 8001 by default)."""

from __future__ import annotations

import sys

from services.common.cli import fail, parse_settings, serve
from services.flow.settings import FlowSettings

PROG = "python -m services.flow"


def main(argv: list[str] | None = None) -> None:
    settings = parse_settings(
        FlowSettings,
        PROG,
        "The flowdance flow service: POST /flow turns batches of frame pairs into optical flow "
        "with a dance.flow backend (DIS by default), micro-batched; /healthz, /readyz, /metrics.",
        argv,
    )
    # Imported after the flags are parsed, so that --help and flag errors answer at once.
    from dance.flow import FlowError
    from services.flow.app import build_estimator, create_app

    try:
        estimator = build_estimator(settings)
    except (FlowError, TypeError) as exc:
        fail(PROG, f"cannot start flow backend {settings.flow_backend!r} with options {settings.flow_options}: {exc}")
    serve(create_app(settings, estimator), settings)


if __name__ == "__main__":
    main(sys.argv[1:])
