import os

import pytest

from dance.reward import export


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Every test gets its own on-disk cache, so no test sees another's cached results."""
    monkeypatch.setenv("FLOWDANCE_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
    os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="session")
def model_dir(tmp_path_factory):
    """An exported (untrained) small model: the folder the reward service and OnnxEncoders load."""
    out = tmp_path_factory.mktemp("model")
    assert export.main(["--config", "small", "--untrained", "--seed", "7", "--out", str(out)]) == 0
    return out
