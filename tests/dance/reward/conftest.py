import json
from pathlib import Path

import pytest

from dance.data import extract, synth


@pytest.fixture(scope="session")
def tiny_store(tmp_path_factory):
    """A real store from the real pipeline: 12 synthetic songs of 6 s, one dancer each, 3 held out."""
    root = tmp_path_factory.mktemp("tiny")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("FLOWDANCE_CACHE_DIR", str(root / "cache"))
        assert synth.main(["--out", str(root / "corpus"), "--songs", "12", "--dancers", "1", "--seconds", "6", "--size", "64"]) == 0
        assert extract.main(["--corpus", str(root / "corpus"), "--out", str(root / "store"), "--test-fraction", "0.25"]) == 0
    return root / "store"


@pytest.fixture
def write_manifest():
    """Writes a store folder holding only a manifest (enough for the checks made before any data
    is read); keyword arguments replace manifest fields."""

    def write(folder: Path, **fields) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        manifest = {"feature_version": "aist35-v1", "backend": "dis", "fps": 60, "short_side": 64, "source": "test",
                    "videos": [], "music": {}}  # fmt: skip
        manifest.update(fields)
        (folder / "manifest.json").write_text(json.dumps(manifest))
        return folder

    return write
