"""Which reward model a run was trained with, recorded in its folder and checked before its
policy is scored or resumed.

A policy's observation holds h^m, the music embeddings of one particular export: behind another
model (even one trained on the same data) the same song gives other embeddings, and the policy
silently dances to noise. ``train`` writes ``reward_model.json`` (the export's fingerprint and
shapes) into the run folder; ``train --resume``, ``dance`` and ``evaluate`` compare it with the
model they are given and refuse a different one.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from flowdance_client import RewardModelInfo

IDENTITY_FILE = "reward_model.json"


def record_model(run_dir: Path, info: RewardModelInfo, source: str) -> None:
    """Writes ``run_dir/reward_model.json``: ``info`` and where it came from (a URL or a folder)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    values = {**dataclasses.asdict(info), "providers": list(info.providers), "source": source}
    (run_dir / IDENTITY_FILE).write_text(json.dumps(values, indent=2) + "\n")


def recorded_model(run_dir: Path | None) -> dict | None:
    """What ``run_dir/reward_model.json`` records, or None when there is none (runs from before
    it was written, or a policy copied away from its run)."""
    path = run_dir / IDENTITY_FILE if run_dir is not None else None
    if path is None or not path.is_file():
        return None
    try:
        values = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not readable JSON ({exc}); delete it to skip the reward-model check") from None
    return values if isinstance(values, dict) else None


def model_mismatch(run_dir: Path | None, info: RewardModelInfo, what: str) -> str | None:
    """A message saying how the run's recorded model differs from ``info``; None when they agree or
    nothing was recorded. ``what``: the policy or run, for the message."""
    recorded = recorded_model(run_dir)
    if recorded is None or recorded.get("fingerprint") == info.fingerprint:
        return None
    return (
        f"{what} was trained with reward model {recorded.get('fingerprint')} ({recorded.get('config_name')}, from {recorded.get('source')}), "
        f"but the reward model given now is {info.fingerprint} ({info.config_name}): its music embeddings are not the ones the policy learned. "
        f"Use the model it was trained with, or delete {run_dir / IDENTITY_FILE} to go on anyway."
    )
