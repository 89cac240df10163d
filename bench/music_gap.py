"""How far real songs fall from the synthetic music a reward model was trained on, in the 35 music
features and in the music encoder's h^m.

    python -m bench.music_gap --model-dir demo-out/models --store demo-out/store \\
        --music demo-out/corpus/music --songs demo-out/real-music/sectoid --songs demo-out/real-music/muldjord

For each set of songs (the store's train and test songs of ``--music``, then each ``--songs``
folder) it prints, per feature group, the mean over songs of |song mean - train mean| / train std
averaged over the group's columns (the held-out synthetic songs show what "in distribution" looks
like), the share of feature values outside the train songs' 1st-99th percentile range, beats and
onset peaks per second, and the median cosine of each frame's h^m to its nearest train-song h^m.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.common import BenchError, command_line, fmt, machine_info, markdown_table, report_header, run_cli, write_report
from clients.rl.local_reward import LocalRewardModel
from clients.rl.music_library import MusicLibraryError, audio_files, keep_split
from dance.music import FPS, MusicError, music_features
from flowdance_client import ServiceError

PROG = "python -m bench.music_gap"
GROUPS = {"onset": slice(0, 1), "MFCC": slice(1, 21), "chroma": slice(21, 33)}
NEAREST_SAMPLE = 20_000
"""Train h^m frames the nearest-neighbour cosine is taken over (a random sample, fixed seed)."""


@dataclass
class GapConfig:
    model_dir: str = "demo-out/models"
    store: str = "demo-out/store"
    music: str = "demo-out/corpus/music"
    songs: list[str] = field(default_factory=list)


@dataclass
class SongSet:
    name: str
    features: list[np.ndarray]
    embeddings: list[np.ndarray]
    beats_per_s: list[float]
    peaks_per_s: list[float]


def load_set(name: str, files: Sequence[Path], model: LocalRewardModel) -> SongSet:
    songs = SongSet(name, [], [], [], [])
    for path in tqdm(files, desc=name, unit="song"):
        try:
            music = music_features(path)
        except MusicError as exc:
            raise BenchError(str(exc)) from exc
        seconds = len(music.features) / FPS
        songs.features.append(music.features)
        songs.beats_per_s.append(len(music.beats) / seconds)
        songs.peaks_per_s.append(len(music.peaks) / seconds)
        songs.embeddings.append(model.track_embeddings(model.register_track(path).track_id))
    return songs


def _unit(z: np.ndarray) -> np.ndarray:
    return z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)


def gap_rows(train: SongSet, sets: Sequence[SongSet]) -> list[list[str]]:
    frames = np.concatenate(train.features)
    mean, std = frames.mean(axis=0), frames.std(axis=0) + 1e-9
    low, high = np.percentile(frames, 1, axis=0), np.percentile(frames, 99, axis=0)
    rng = np.random.default_rng(0)
    reference = _unit(np.concatenate(train.embeddings))
    reference = reference[rng.choice(len(reference), min(NEAREST_SAMPLE, len(reference)), replace=False)]
    rows = []
    for songs in sets:
        cells = [songs.name, str(len(songs.features))]
        for columns in GROUPS.values():
            shift = [np.mean(np.abs(f[:, columns].mean(axis=0) - mean[columns]) / std[columns]) for f in songs.features]
            cells.append(fmt(float(np.mean(shift)), 2))
        values = np.concatenate(songs.features)[:, :33]
        outside = (values < low[:33]) | (values > high[:33])
        cells.append(fmt(100 * float(outside.mean()), 1))
        cells += [fmt(float(np.mean(songs.beats_per_s)), 2), fmt(float(np.mean(songs.peaks_per_s)), 2)]
        nearest = [np.max(_unit(e) @ reference.T, axis=1) for e in songs.embeddings]
        cells.append(fmt(float(np.median(np.concatenate(nearest))), 3))
        rows.append(cells)
    return rows


def run(config: GapConfig, command: str, out: Path | None) -> None:
    try:
        model = LocalRewardModel(config.model_dir)
        files = audio_files(config.music)
        train = load_set("synthetic train songs", keep_split(files, config.store, "train"), model)
        sets = [train, load_set("synthetic held-out songs", keep_split(files, config.store, "test"), model)]
        for folder in config.songs:
            sets.append(load_set(Path(folder).name, audio_files(folder), model))
    except (ServiceError, MusicLibraryError) as exc:
        raise BenchError(str(exc)) from exc
    headers = ["songs", "n", *[f"{g} shift (train SDs)" for g in GROUPS], "% values outside train 1-99 %", "beats/s",
               "onset peaks/s", "median cos to nearest train h^m"]
    machine = machine_info()
    text = report_header("Real songs against the reward model's training music", command, config, machine)
    text += "\n" + markdown_table(headers, gap_rows(train, sets))
    write_report(text, out, config, machine, command)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    default = GapConfig()
    parser.add_argument("--model-dir", default=default.model_dir, help="exported reward model (default: %(default)s)")
    parser.add_argument("--store", default=default.store, help="extracted store whose manifest splits --music into train/test (default: %(default)s)")
    parser.add_argument("--music", default=default.music, help="the training corpus's music folder (default: %(default)s)")
    parser.add_argument("--songs", action="append", default=[], help="a folder of other songs to compare (repeat for several)")
    parser.add_argument("--out", type=Path, help="also write the report here (and its config as .json)")
    args = parser.parse_args(argv)
    config = GapConfig(args.model_dir, args.store, args.music, args.songs)
    return run_cli(PROG, lambda: run(config, command_line(PROG, argv), args.out))


if __name__ == "__main__":
    raise SystemExit(main())
