"""python -m services.reward: serve POST /reward and /tracks (port 8000 by default)."""

from __future__ import annotations

import sys

from services.common.cli import fail, parse_settings, serve
from services.reward.settings import RewardSettings

PROG = "python -m services.reward"


def main(argv: list[str] | None = None) -> None:
    settings = parse_settings(
        RewardSettings,
        PROG,
        "The flowdance reward service: POST /reward scores motion (frame pairs or flow) against music "
        "(feature windows or registered tracks) with the exported ONNX encoders, micro-batched; "
        "POST /tracks and GET /tracks/{id} manage the track cache; /healthz, /readyz, /metrics.",
        argv,
    )
    # Imported after the flags are parsed, so that --help and flag errors answer at once.
    from dance.reward.runtime import ModelError
    from services.reward.app import build_encoders, create_app

    try:
        encoders = build_encoders(settings)
    except ModelError as exc:
        fail(PROG, str(exc))
    serve(create_app(settings, encoders), settings)


if __name__ == "__main__":
    main(sys.argv[1:])
