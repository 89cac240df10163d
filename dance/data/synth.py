"""Build a synthetic dance corpus in the AIST layout: ``python -m dance.data.synth --out DIR``.

Each song is synthetic music of an AIST genre at the AIST prior tempo of its music id, danced by
several rendered dancers (dance.data.synth_dancer)::

    DIR/videos/g{GG}_sBM_c01_d{NN}_m{GG}{k}_ch{NN}.mp4   60 FPS
    DIR/music/m{GG}{k}.wav                              (+ .json: its true beats)
    DIR/joints/<video stem>.npy                         (T, 15, 2) float32 pixels
    DIR/synth_config.json                               the SynthConfig that built it

``--held-out-songs N`` writes only music instead: the N songs that a corpus of ``--songs`` + N
would add to this one, so their music ids are none of the corpus's, for a dancer's validation
rounds on songs that neither the reward model nor the dancer is trained on::

    DIR/m{GG}{k}.wav (+ .json)                          DIR/held_out_config.json
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dance.data import synth_dancer
from dance.data.store import ConfigMismatch, atomic_write, claim_config, remove_partial_files, save_npy
from dance.data.synth_music import GENRES, synth_track
from dance.music import tempo_prior

SONGS_PER_GENRE = 6  # AIST has music ids m{GG}0 .. m{GG}5 per genre
MAX_DANCERS = 99  # dancer ids are two digits
CONFIG_FILE = "synth_config.json"
HELD_OUT_CONFIG_FILE = "held_out_config.json"


@dataclass(frozen=True)
class SynthConfig:
    """What ``python -m dance.data.synth`` builds; saved as DIR/synth_config.json."""

    songs: int = 24
    dancers: int = 2
    seconds: float = 20.0
    width: int = 128
    height: int = 128
    seed: int = 0
    genres: tuple[str, ...] = GENRES


@dataclass(frozen=True)
class SongPlan:
    music_id: str
    genre: str
    bpm: float
    seed: int


@dataclass(frozen=True)
class VideoPlan:
    video_id: str
    song: SongPlan
    dancer_index: int  # into the corpus' dancer pool: the same dancer performs several songs
    seed: int


class SynthError(ValueError):
    """Settings that cannot make a corpus, or an output folder built with other settings."""


def check_config(config: SynthConfig) -> None:
    """Raise SynthError for settings that cannot make an AIST-layout corpus."""
    unknown = [g for g in config.genres if g not in GENRES]
    if unknown or not config.genres:
        raise SynthError(f"unknown genre(s) {' '.join(unknown) or '(none given)'}; choose from {' '.join(GENRES)}")
    if len(set(config.genres)) != len(config.genres):
        raise SynthError("each genre may be given once")
    if not 1 <= config.songs <= SONGS_PER_GENRE * len(config.genres):
        raise SynthError(
            f"--songs must be 1..{SONGS_PER_GENRE * len(config.genres)} "
            f"({SONGS_PER_GENRE} AIST music ids per genre x {len(config.genres)} genres)"
        )
    if not 1 <= config.dancers <= MAX_DANCERS:
        raise SynthError(f"--dancers must be 1..{MAX_DANCERS}")
    if not config.seconds >= 2.0:
        raise SynthError("--seconds must be at least 2 (music features need >= 1 s of audio)")
    if min(config.width, config.height) < 32 or config.width % 2 or config.height % 2:
        raise SynthError("--size sides must be even and at least 32 pixels")


def plan_corpus(config: SynthConfig) -> list[VideoPlan]:
    """Which songs and videos to make: songs round-robin over the genres, each genre's music
    ids drawn without repetition, deterministic in the config."""
    check_config(config)
    rng = np.random.default_rng(config.seed)
    ks = {g: rng.permutation(SONGS_PER_GENRE) for g in config.genres}
    songs = []
    for i in range(config.songs):
        genre = config.genres[i % len(config.genres)]
        music_id = f"m{genre}{ks[genre][i // len(config.genres)]}"
        songs.append(SongPlan(music_id, genre, tempo_prior(music_id), int(rng.integers(2**31))))
    # Like AIST, each dancer performs about two songs.
    pool = max(config.dancers, min(MAX_DANCERS, config.songs * config.dancers // 2))
    videos = []
    for s, song in enumerate(songs):
        for c in range(config.dancers):
            dancer = (s * config.dancers + c) % pool
            video_id = f"g{song.genre}_sBM_c01_d{dancer + 1:02d}_{song.music_id}_ch{c + 1:02d}"
            videos.append(VideoPlan(video_id, song, dancer, int(rng.integers(2**31))))
    return videos


def build_corpus(out: Path, config: SynthConfig, progress: bool = True) -> list[VideoPlan]:
    """Write the corpus of ``config`` under ``out``; videos already there are kept (resumable)."""
    plans = plan_corpus(config)
    claim_config(out / CONFIG_FILE, config)
    remove_partial_files(out)
    pool_rng = np.random.default_rng([config.seed, 1])
    pool = [
        synth_dancer.random_dancer(pool_rng, config.width, config.height)
        for _ in range(max(p.dancer_index for p in plans) + 1)
    ]
    tracks = {}
    n_frames = int(round(config.seconds * synth_dancer.FPS))
    for plan in tqdm(plans, desc="dancers", unit="video", disable=not progress):
        video = out / "videos" / f"{plan.video_id}.mp4"
        joints_file = out / "joints" / f"{plan.video_id}.npy"
        song = plan.song
        if song.music_id not in tracks:
            # Re-synthesised even when the wav exists: the dancer needs its beats and loudness.
            tracks[song.music_id] = synth_track(
                out / "music" / f"{song.music_id}.wav", song.bpm, song.genre, config.seconds, song.seed
            )
        if video.is_file() and joints_file.is_file():
            continue
        track = tracks[song.music_id]
        # A per-video seed: the same dancer dances each song differently.
        dancer = replace(pool[plan.dancer_index], seed=plan.seed)
        joints = synth_dancer.dance(track.beat_times, track.accents, track.energy, song.genre, dancer, n_frames)
        save_npy(joints_file, joints)
        frames = synth_dancer.render(joints, dancer, config.width, config.height)
        atomic_write(video, lambda tmp: synth_dancer.write_video(tmp, frames, config.width, config.height))
    return plans


@dataclass(frozen=True)
class HeldOutConfig:
    """What ``--held-out-songs`` builds; saved as DIR/held_out_config.json."""

    corpus: SynthConfig
    songs: int


def write_held_out_music(out: Path, corpus: SynthConfig, count: int) -> list[SongPlan]:
    """Write the ``count`` songs that come after ``corpus``'s in its plan to ``out`` (wav + truth json).

    The plan draws each genre's music ids without repetition, so these ids are not the corpus's; the
    corpus's songs are the plan's first ``corpus.songs`` whatever ``count`` is (its songs and seeds are
    drawn before any video's), which a test checks. Existing wavs are rewritten identically.
    """
    if count < 1:
        raise SynthError(f"--held-out-songs must be at least 1, got {count}")
    limit = SONGS_PER_GENRE * len(corpus.genres)
    if corpus.songs + count > limit:
        raise SynthError(f"--songs {corpus.songs} + --held-out-songs {count} is more than the {limit} AIST music ids of "
                         f"{len(corpus.genres)} genres; ask for at most {limit - corpus.songs} held-out songs")
    claim_config(out / HELD_OUT_CONFIG_FILE, HeldOutConfig(corpus, count))
    plans = plan_corpus(replace(corpus, songs=corpus.songs + count))
    songs = list(dict.fromkeys(p.song for p in plans))[corpus.songs:]
    for song in songs:
        synth_track(out / f"{song.music_id}.wav", song.bpm, song.genre, corpus.seconds, song.seed)
    return songs


def _size(text: str) -> tuple[int, int]:
    try:
        if "x" in text:
            w, h = text.lower().split("x")
            return int(w), int(h)
        return int(text), int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be N or WxH (e.g. 128 or 160x128), got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    defaults = SynthConfig()
    parser = argparse.ArgumentParser(
        prog="python -m dance.data.synth",
        description="Generate a synthetic dance corpus (music + rendered dancers + joints) in the AIST layout.",
    )
    parser.add_argument("--out", type=Path, default=Path("demo-out/corpus"), help="output folder (default: %(default)s)")
    parser.add_argument("--songs", type=int, default=defaults.songs, help="number of songs (default: %(default)s)")
    parser.add_argument("--dancers", type=int, default=defaults.dancers, help="dancers (videos) per song (default: %(default)s)")
    parser.add_argument("--seconds", type=float, default=defaults.seconds, help="length of every song and video (default: %(default)s)")
    parser.add_argument("--size", type=_size, default=(defaults.width, defaults.height), help="frame size, N or WxH pixels (default: 128)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="random seed; the corpus is deterministic in all options (default: %(default)s)")
    parser.add_argument(
        "--genres", nargs="+", default=list(defaults.genres), metavar="GG",
        help=f"AIST genres to use, songs round-robin over them (default: all: {' '.join(GENRES)})",
    )  # fmt: skip
    parser.add_argument(
        "--held-out-songs", type=int, default=0, metavar="N",
        help="write only music: the N songs a corpus of these settings does not have (other music ids), e.g. "
             "for `clients.rl.train --validate-music`; 0 (default) builds the corpus",
    )  # fmt: skip
    args = parser.parse_args(argv)
    config = SynthConfig(
        songs=args.songs, dancers=args.dancers, seconds=args.seconds, width=args.size[0], height=args.size[1],
        seed=args.seed, genres=tuple(g.upper() for g in args.genres),
    )  # fmt: skip
    try:
        check_config(config)
    except SynthError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        if args.held_out_songs:
            songs = write_held_out_music(args.out, config, args.held_out_songs)
            print(f"wrote {len(songs)} held-out songs ({' '.join(s.music_id for s in songs)}) to {args.out}")
            return 0
        plans = build_corpus(args.out, config)
    except (SynthError, ConfigMismatch, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {len(plans)} videos of {config.songs} songs to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
