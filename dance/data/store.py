"""The extracted store: per-video flows, per-song music features and a manifest.

Layout (written by ``python -m dance.data.extract``)::

    STORE/manifest.json          written last: a store with a manifest is complete
    STORE/extract_config.json    the ExtractConfig that made it
    STORE/flows/<video_id>.npy   (T, 2, H, W) float16, px/frame at the stored size, row 0 zeros
    STORE/joints/<video_id>.npy  (T, J, 2) float32 joint pixels at the stored size (synthetic only)
    STORE/music/<music_id>.npz   dance.music.MusicFeatures.save
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

MANIFEST = "manifest.json"
SPLITS = ("train", "test")


class StoreError(ValueError):
    """A store that is missing, incomplete, or asked for something it does not hold."""


class Store:
    """Read-only view of an extracted store; flows are memory-mapped, not loaded."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        manifest_file = self.path / MANIFEST
        if not manifest_file.is_file():
            raise StoreError(
                f"{self.path} is not a complete store ({MANIFEST} missing); "
                "run `python -m dance.data.extract` (again) to finish it"
            )
        raw = manifest_file.read_bytes()
        try:
            self.manifest: dict[str, Any] = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise StoreError(f"{manifest_file} is not valid JSON: {exc}") from exc
        self.manifest_hash = hashlib.sha256(raw).hexdigest()
        self._by_id = {v["video_id"]: v for v in self.manifest["videos"]}

    def videos(self, split: str | None = None) -> list[dict[str, Any]]:
        """Manifest entries of the videos in ``split`` ("train" / "test"; None: all)."""
        if split is not None and split not in SPLITS:
            raise StoreError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
        return [v for v in self.manifest["videos"] if split is None or v["split"] == split]

    def flows(self, video_id: str) -> np.ndarray:
        """Memory-mapped float16 (T, 2, H, W) flow of one video; row t is frame t-1 -> t."""
        return np.load(self.path / self._video(video_id)["flow"], mmap_mode="r")

    def joints(self, video_id: str) -> np.ndarray | None:
        """float32 (T, J, 2) joint pixels at the stored size, or None when the corpus had none."""
        rel = self._video(video_id)["joints"]
        return None if rel is None else np.load(self.path / rel)

    def music(self, music_id: str):
        """The MusicFeatures of one song."""
        entry = self.manifest["music"].get(music_id)
        if entry is None:
            raise StoreError(f"store {self.path} has no music {music_id!r}")
        from dance.music import MusicFeatures

        return MusicFeatures.load(self.path / entry["path"])

    def _video(self, video_id: str) -> dict[str, Any]:
        try:
            return self._by_id[video_id]
        except KeyError:
            raise StoreError(f"store {self.path} has no video {video_id!r}") from None


def atomic_write(path: Path, write) -> None:
    """Call ``write(tmp_path)`` then rename onto ``path``, so readers never see a partial file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    # Keep the real suffix last: np.savez and friends append their own suffix otherwise.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp" + path.suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_npy(path: Path, array: np.ndarray) -> None:
    """Atomically write ``array`` as .npy."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.save(f, array)

    atomic_write(path, write)


def save_json(path: Path, obj: Any) -> None:
    """Atomically write ``obj`` as indented JSON."""
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(obj, indent=1)))


def remove_partial_files(root: Path) -> int:
    """Delete temp files that a killed run left behind; returns how many."""
    stale = list(root.rglob(".*.tmp*")) if root.is_dir() else []
    for p in stale:
        p.unlink()
    return len(stale)


class ConfigMismatch(ValueError):
    """A folder that was made with other settings than the ones asked for now."""


def claim_config(path: Path, config: Any, run_only: tuple[str, ...] = ()) -> None:
    """Save the dataclass ``config`` as JSON at ``path``, or, when a config is already there,
    raise ConfigMismatch unless it agrees on every field outside ``run_only``: a rerun may finish
    a folder but never mix two settings in it."""
    wanted = json.loads(json.dumps(asdict(config)))
    if path.is_file():
        existing = json.loads(path.read_text())
        changed = sorted(k for k in wanted.keys() | existing.keys() if k not in run_only and existing.get(k) != wanted.get(k))
        if changed:
            raise ConfigMismatch(
                f"{path.parent} was made with other settings ({', '.join(changed)} differ, see {path}); "
                "choose another output folder or delete that one"
            )
        return
    save_json(path, wanted)
