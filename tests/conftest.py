import os

import pytest


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Every test gets its own on-disk cache, so no test sees another's cached results."""
    monkeypatch.setenv("FLOWDANCE_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
    os.environ.setdefault("MUJOCO_GL", "egl")
