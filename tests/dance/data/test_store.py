import json

import numpy as np
import pytest

from dance.data.store import Store, StoreError, remove_partial_files, save_json, save_npy


@pytest.fixture
def store_dir(tmp_path):
    flow = np.zeros((5, 2, 4, 6), np.float16)
    flow[1:, 0] = 1.5
    (tmp_path / "flows").mkdir()
    np.save(tmp_path / "flows" / "a.npy", flow)
    np.save(tmp_path / "flows" / "b.npy", -flow)
    manifest = {
        "feature_version": "aist35-v1", "backend": "dis", "fps": 60, "short_side": 4, "source": "x",
        "videos": [
            {"video_id": "a", "music_id": "mBR0", "split": "train", "frames": 5, "height": 4, "width": 6,
             "flow": "flows/a.npy", "joints": None},
            {"video_id": "b", "music_id": "mPO1", "split": "test", "frames": 5, "height": 4, "width": 6,
             "flow": "flows/b.npy", "joints": None},
        ],
        "music": {},
    }
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    return tmp_path


def test_reads_manifest_splits_and_memory_mapped_flows(store_dir):
    store = Store(store_dir)
    assert [v["video_id"] for v in store.videos()] == ["a", "b"]
    assert [v["video_id"] for v in store.videos("test")] == ["b"]
    flow = store.flows("a")
    assert isinstance(flow, np.memmap) and flow.dtype == np.float16 and flow.shape == (5, 2, 4, 6)
    assert float(flow[0].max()) == 0.0 and float(flow[3, 0, 2, 2]) == 1.5
    assert store.joints("a") is None


def test_manifest_hash_changes_with_the_manifest(store_dir):
    first = Store(store_dir).manifest_hash
    assert Store(store_dir).manifest_hash == first
    m = json.loads((store_dir / "manifest.json").read_text())
    m["short_side"] = 8
    (store_dir / "manifest.json").write_text(json.dumps(m))
    assert Store(store_dir).manifest_hash != first


def test_clear_errors(store_dir, tmp_path_factory):
    store = Store(store_dir)
    with pytest.raises(StoreError, match="no video"):
        store.flows("zzz")
    with pytest.raises(StoreError, match="no music"):
        store.music("mBR0")
    with pytest.raises(StoreError, match="split"):
        store.videos("val")
    with pytest.raises(StoreError, match="not a complete store"):
        Store(tmp_path_factory.mktemp("empty"))


def test_atomic_writes_leave_no_temp_files(tmp_path):
    save_npy(tmp_path / "sub" / "x.npy", np.arange(3))
    save_json(tmp_path / "m.json", {"k": 1})
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["m.json", "sub", "x.npy"]
    np.testing.assert_array_equal(np.load(tmp_path / "sub" / "x.npy"), [0, 1, 2])
    (tmp_path / "sub" / ".y.npy.abc.tmp.npy").write_bytes(b"half")
    assert remove_partial_files(tmp_path) == 1
    assert not list(tmp_path.rglob(".*"))


def test_music_round_trips_through_the_store(store_dir):
    from dance.music import MusicFeatures

    features = np.random.default_rng(0).normal(size=(5, 35)).astype(np.float32)
    MusicFeatures(features, beats=np.array([1, 3]), peaks=np.array([2]), bpm=120.0, source="x").save(
        store_dir / "music" / "mBR0.npz"
    )
    manifest = json.loads((store_dir / "manifest.json").read_text())
    manifest["music"]["mBR0"] = {"path": "music/mBR0.npz", "split": "train"}
    (store_dir / "manifest.json").write_text(json.dumps(manifest))
    music = Store(store_dir).music("mBR0")
    np.testing.assert_array_equal(music.features, features)
    assert music.beats.tolist() == [1, 3] and music.bpm == 120.0


def test_claim_config_refuses_other_settings_but_not_run_only_ones(tmp_path):
    from dataclasses import dataclass

    from dance.data.store import ConfigMismatch, claim_config

    @dataclass
    class Config:
        size: int = 64
        workers: int = 1

    path = tmp_path / "config.json"
    claim_config(path, Config())
    assert json.loads(path.read_text()) == {"size": 64, "workers": 1}
    claim_config(path, Config())
    claim_config(path, Config(workers=4), run_only=("workers",))
    with pytest.raises(ConfigMismatch, match="size differ"):
        claim_config(path, Config(size=32), run_only=("workers",))
    with pytest.raises(ConfigMismatch, match="workers differ"):
        claim_config(path, Config(workers=4))
