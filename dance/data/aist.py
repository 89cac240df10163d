"""Index of an AIST-layout dance folder: parse AIST video names, pair videos with music, split.

Layout (the real AIST Dance DB and our synthetic corpus alike)::

    ROOT/videos/gBR_sBM_c01_d04_mBR0_ch01.mp4
    ROOT/music/mBR0.wav
    ROOT/joints/gBR_sBM_c01_d04_mBR0_ch01.npy   (optional; synthetic corpus only)
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

GENRES = ("BR", "PO", "LO", "MH", "LH", "HO", "WA", "KR", "JS", "JB")
VIDEO_SUFFIXES = (".mp4",)

# Video name: g{GG}_s{SS}_c{NN}_d{NN}[_d{NN}...]_m{GG}{k}_ch{NN}; group dances list every dancer.
_NAME = re.compile(
    r"g(?P<genre>[A-Z]{2})_(?P<situation>s[A-Z]{2})_(?P<camera>c\d{2})"
    r"(?P<dancers>(?:_d\d{2})+)_(?P<music>m(?P<music_genre>[A-Z]{2})\d)_(?P<choreography>ch\d{2})"
)


class AistError(ValueError):
    """An AIST folder that cannot be indexed (strict mode, or nothing to index)."""


class AistWarning(UserWarning):
    """A video skipped while indexing: malformed name or missing music."""


@dataclass(frozen=True)
class AistName:
    """Fields of an AIST video name, e.g. genre "BR", situation "sBM", camera "c01",
    dancers ("d04",), music "mBR0", choreography "ch01"."""

    genre: str
    situation: str
    camera: str
    dancers: tuple[str, ...]
    music: str
    choreography: str


@dataclass(frozen=True)
class AistEntry:
    """One indexed video with its music (and joints when the corpus has them)."""

    video_id: str
    name: AistName
    video: Path
    music: Path
    joints: Path | None

    @property
    def music_id(self) -> str:
        return self.name.music


def parse_name(name: str) -> AistName:
    """Fields of an AIST video name (a stem, file name or path); ValueError if malformed."""
    stem = Path(name).name
    for suffix in VIDEO_SUFFIXES:
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
    match = _NAME.fullmatch(stem)
    if match is None:
        raise ValueError(
            f"{name!r} is not an AIST video name (expected g{{GG}}_s{{SS}}_c{{NN}}_d{{NN}}_m{{GG}}{{k}}_ch{{NN}}, "
            "e.g. gBR_sBM_c01_d04_mBR0_ch01)"
        )
    for field in ("genre", "music_genre"):
        if match[field] not in GENRES:
            raise ValueError(f"{name!r}: unknown AIST genre {match[field]!r} (known: {' '.join(GENRES)})")
    return AistName(
        genre=match["genre"],
        situation=match["situation"],
        camera=match["camera"],
        dancers=tuple(match["dancers"].strip("_").split("_")),
        music=match["music"],
        choreography=match["choreography"],
    )


def build_index(
    root: str | Path, situation: str | None = "sBM", camera: str | None = "c01", strict: bool = False
) -> list[AistEntry]:
    """Every video under ROOT/videos of the chosen situation and camera (None: any), paired with
    ROOT/music/<music id>.wav, sorted by video id.

    Malformed names and videos without music are skipped with an AistWarning, or raise AistError
    when ``strict``.
    """
    root = Path(root)
    video_dir, music_dir, joints_dir = root / "videos", root / "music", root / "joints"
    if not video_dir.is_dir():
        raise AistError(f"{root} is not an AIST-layout folder: {video_dir} does not exist")
    entries = []
    # Hidden files are other tools' temporaries and metadata (e.g. "._x.mp4"), not videos.
    for video in sorted(p for p in video_dir.iterdir() if p.suffix in VIDEO_SUFFIXES and not p.name.startswith(".")):
        try:
            name = parse_name(video.name)
        except ValueError as exc:
            _report(strict, f"skipping {video}: {exc}")
            continue
        if (situation is not None and name.situation != situation) or (camera is not None and name.camera != camera):
            continue
        music = music_dir / f"{name.music}.wav"
        if not music.is_file():
            _report(strict, f"skipping {video}: its music {music} does not exist")
            continue
        joints = joints_dir / f"{video.stem}.npy"
        entries.append(AistEntry(video.stem, name, video, music, joints if joints.is_file() else None))
    return entries


def split_by_music(
    entries: list[AistEntry], test_fraction: float, seed: int = 0
) -> tuple[list[AistEntry], list[AistEntry]]:
    """(train, test) split by music id, so no song is on both sides.

    round(test_fraction * n_music) songs go to test, at least one when test_fraction > 0 and
    there are >= 2 songs, and never all of them. Deterministic in (music ids, seed).
    """
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {test_fraction}")
    music_ids = sorted({e.music_id for e in entries})
    n_test = min(round(test_fraction * len(music_ids)), max(len(music_ids) - 1, 0))
    if test_fraction > 0 and len(music_ids) >= 2:
        n_test = max(n_test, 1)
    order = np.random.default_rng(seed).permutation(len(music_ids))
    test_ids = {music_ids[i] for i in order[:n_test]}
    train = [e for e in entries if e.music_id not in test_ids]
    test = [e for e in entries if e.music_id in test_ids]
    return train, test


def _report(strict: bool, message: str) -> None:
    if strict:
        raise AistError(message)
    warnings.warn(message, AistWarning, stacklevel=3)
