"""A tiny synthetic corpus and its extracted store, built once per session for the data tests."""

from pathlib import Path

import pytest

from dance.data.extract import ExtractConfig, extract
from dance.data.synth import SynthConfig, build_corpus

# Three genres so that the songs' tempos (AIST priors) are not all the same; 96 px keeps DIS cheap.
TINY = SynthConfig(songs=3, dancers=2, seconds=6.0, width=96, height=96, seed=7, genres=("BR", "HO", "LO"))


@pytest.fixture(scope="session")
def tiny_config() -> SynthConfig:
    return TINY


@pytest.fixture(scope="session")
def tiny_corpus(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("corpus")
    build_corpus(root, TINY, progress=False)
    return root


@pytest.fixture(scope="session")
def tiny_store(tiny_corpus, tmp_path_factory) -> Path:
    # A session fixture outlives the per-test cache of tests/conftest.py: give it its own.
    cache = tmp_path_factory.mktemp("music-cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("FLOWDANCE_CACHE_DIR", str(cache))
    try:
        out = tmp_path_factory.mktemp("store")
        extract(ExtractConfig(corpus=str(tiny_corpus), short_side=48, test_fraction=0.34), out, progress=False)
    finally:
        mp.undo()
    return out
