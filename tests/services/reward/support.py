"""What the reward service's API tests share: settings for an app under test."""

from __future__ import annotations

from services.reward.settings import RewardSettings

BODY_LIMIT = 2**20


def settings_for(model_dir, **overrides) -> RewardSettings:
    # Batching, not admission, is under test here: a delay bound would turn away clients on a busy machine.
    base = dict(model_dir=model_dir, max_batch=16, max_wait_ms=30.0, max_body_bytes=BODY_LIMIT, ort_intra_op_threads=1, log_level="warning",
                max_delay_ms=600_000.0)
    return RewardSettings(**{**base, **overrides})
