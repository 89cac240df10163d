"""Flags generated from the settings classes, against env vars."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.common.cli import parse_settings
from services.reward.settings import RewardSettings


def test_flags_override_env_vars_which_override_defaults(monkeypatch):
    monkeypatch.setenv("FLOWDANCE_MAX_BATCH", "8")
    monkeypatch.setenv("FLOWDANCE_TRACK_CACHE_SIZE", "3")
    settings = parse_settings(RewardSettings, "prog", "", ["--max-batch", "4", "--model-dir", "m", "--flow-options", '{"preset": "fast"}'])
    assert settings.max_batch == 4 and settings.track_cache_size == 3 and settings.model_dir == Path("m")
    assert settings.flow_options == {"preset": "fast"}
    assert settings.port == 8000 and settings.host == "127.0.0.1" and settings.api_key is None


def test_choice_settings_refuse_other_values(capsys):
    with pytest.raises(SystemExit) as exit_:
        parse_settings(RewardSettings, "prog", "", ["--device", "tpu"])
    assert exit_.value.code == 2
    assert "invalid choice: 'tpu'" in capsys.readouterr().err
