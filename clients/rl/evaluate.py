"""The paper's Table 1 for our agents on held-out music: ``python -m clients.rl.evaluate``.

For one agent and each method — trained policies (``--policy rm=CKPT``: Proposed w/ RM,
``--policy no-rm=CKPT``: Proposed w/o RM), BPM-based control and a random policy — each held-out
song is performed (``clients.rl.rollouts.perform``) once per seed, and the kinematic beats of the
dance are scored against the song's beats and onset peaks (F1@1/16, F1@1/32, F1@1/64 and
AlignScore, `dance.metrics.motion_music_scores`), reported as mean ± standard error over songs
and seeds. Reference rows: the paper's own numbers, the dataset's own dancers (kinematic beats of
their joints, as the paper's AIST++ row), and for every method a control that scores the same
dance against a different song's beats: a dance that follows *its* music should score higher
there than against another song.

Writes into ``--out``: ``table.md``, ``table.json``, ``evaluate_config.json``, one cached result
per (method, song, seed) in ``results/`` (a rerun skips those), the songs as danced (cut to
``--max-seconds``) in ``songs/``, with ``--videos`` side-by-side dance videos per song with
the music (``videos/<song>.mp4``) for a listener to compare, and ``index.html``: the table and
those videos on one self-contained page (relative links only; open it from the folder or serve it).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import html
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from clients.rl.baselines import BPMPolicy, RandomPolicy, song_seed
from clients.rl.config import service_api_key
from clients.rl.envs import SHORT_NAMES, make_dance_env, resolve_env_id
from clients.rl.envs.frames import resize_frame
from clients.rl.l1_flow_reward import RawMusicPolicy, l1_flow_distance
from clients.rl.local_reward import reward_scorer
from clients.rl.media import MediaError, cut_song, hstack_videos, labelled, marked, write_video
from clients.rl.model_identity import model_mismatch
from clients.rl.music_library import MusicLibraryError, audio_files, keep_split
from clients.rl.rollouts import DanceError, Performance, find_run_config, load_policy, perform, policy_file, run_folder
from clients.rl.table import METHOD_LABELS, TableRow, dataset_rows, html_table, markdown_table, paper_rows, row, score_record
from dance.data.real_music import RealMusicError, beats_file_for, read_beats_file
from dance.data.store import ConfigMismatch, Store, StoreError, claim_config, save_json
from dance.music import AUDIO_SUFFIXES, N_FEATURES, MusicError, MusicFeatures, music_features
from dance.reward.preprocess import prepare_flow
from flowdance_client import FlowClient, RewardModelInfo, RewardScorer, ServiceError

CONFIG_FILE = "evaluate_config.json"
BUILTIN_METHODS = ("bpm", "random")
METHOD_ORDER = ("rm", "no-rm", "bpm", "random")
FLOW_CHUNK = 64
"""Frame pairs per flow request when measuring a finished dance's L1 distance to a human video."""

class EvaluateError(RuntimeError):
    """A problem the user can fix (no songs, bad flag); reported without a traceback."""


@dataclass
class EvaluateConfig:
    """What `python -m clients.rl.evaluate` was asked to do; saved as ``evaluate_config.json`` in ``out``."""

    agent: str = "cartpole"
    policies: list[str] = field(default_factory=list)
    data: str = "demo-out/store"
    music: str | None = None
    reward_url: str = "http://127.0.0.1:8000"
    reward_model: str | None = None
    flow_url: str | None = None
    api_key: str | None = None
    seeds: list[int] = field(default_factory=lambda: [0])
    max_seconds: float = 30.0
    frame_size: int = 64
    video_size: int = 128
    out: str | None = None
    videos: bool = True
    ready_timeout: float = 60.0

    @property
    def out_dir(self) -> Path:
        return Path(self.out) if self.out else Path("demo-out") / "evaluate" / self.agent


# A rerun may add methods, seeds or songs, or point at the services elsewhere; what a cached result
# depends on (agent, song length, frame sizes) must stay the same.
RUN_ONLY_FIELDS = ("policies", "data", "music", "reward_url", "reward_model", "flow_url", "api_key", "seeds", "out", "videos", "ready_timeout")


@dataclass(frozen=True)
class Method:
    """One row of the table: a built-in baseline, or a checkpoint (``checkpoint`` set)."""

    name: str
    checkpoint: Path | None = None

    @property
    def label(self) -> str:
        return METHOD_LABELS.get(self.name, self.name)

    @functools.cached_property
    def tag(self) -> str:
        """Cache folder name: the method, plus which checkpoint (several may be pooled in one row).
        Computed once: it reads the whole checkpoint, and every (song, seed) asks for it."""
        if self.checkpoint is None:
            return self.name
        # The file's bytes too: a run trained further into the same model.zip must not reuse old dances.
        digest = hashlib.sha1(str(self.checkpoint.resolve()).encode())
        if self.checkpoint.is_file():
            digest.update(self.checkpoint.read_bytes())
        return f"{self.name}-{self.checkpoint.stem}-{digest.hexdigest()[:8]}"


@dataclass(frozen=True)
class Song:
    """A held-out song as danced: ``audio`` cut to ``--max-seconds``, its features and its name.
    ``beats``: where ``music.beats`` came from, "tracked" (`music_features`) or "reference" (a
    beats file beside the song)."""

    name: str
    audio: Path
    music: MusicFeatures
    beats: str = "tracked"


@dataclass(frozen=True)
class SongVideo:
    """One song's side-by-side video (``path``) and the labels of the methods in it, left to right."""

    song: Song
    path: Path
    labels: list[str]


def with_reference_beats(music: MusicFeatures, beats_file: Path) -> MusicFeatures:
    """``music`` with its beats replaced by the times ``(B,)`` in seconds of ``beats_file``, as
    frames inside the features."""
    try:
        times = read_beats_file(beats_file)
    except (RealMusicError, OSError) as exc:
        raise EvaluateError(f"reference beats {beats_file}: {exc}") from exc
    frames = np.unique(np.round(times * music.fps).astype(np.int64))
    return dataclasses.replace(music, beats=frames[(frames >= 0) & (frames < len(music.features))])


def parse_policies(specs: Sequence[str]) -> list[Method]:
    """``METHOD=CKPT`` strings → checkpoint methods; the built-ins (``bpm``, ``random``) take no checkpoint."""
    methods = []
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep or not name.strip() or not path.strip():
            raise EvaluateError(f"--policy takes METHOD=CKPT (e.g. rm=runs/cartpole/model.zip), got {spec!r}")
        if name.strip() in BUILTIN_METHODS:
            raise EvaluateError(f"--policy {spec!r}: {name!r} is a built-in baseline and needs no checkpoint")
        # A checkpoint that is there but will not load is a row of the table; a path that names
        # nothing is a typo, said before anything is danced.
        checkpoint = policy_file(Path(path.strip()))
        if checkpoint is None:
            raise EvaluateError(f"--policy {spec!r}: there is no file {path.strip()}")
        methods.append(Method(name.strip(), checkpoint))
    return methods


def ordered_methods(checkpoints: Sequence[Method]) -> list[Method]:
    """Checkpoint methods then the baselines, in the paper's order (unknown names after, as given)."""
    methods = list(checkpoints) + [Method(name) for name in BUILTIN_METHODS]
    rank = {name: i for i, name in enumerate(METHOD_ORDER)}
    return sorted(methods, key=lambda m: rank.get(m.name, len(rank)))


def held_out_audio(config: EvaluateConfig) -> list[Path]:
    """The songs to dance to: ``--music`` files (less the store's train songs), else the store's test songs."""
    if config.music:
        files = audio_files(config.music)
        return keep_split(files, config.data, "test")
    try:
        store = Store(config.data)
    except StoreError as exc:
        raise EvaluateError(f"no songs: {exc}; or give a folder of songs with --music") from exc
    corpus_music = Path(store.manifest.get("source", "")) / "music"
    found, missing = [], []
    for music_id, entry in sorted(store.manifest["music"].items()):
        if entry.get("split") != "test":
            continue
        candidates = [corpus_music / f"{music_id}{suffix}" for suffix in AUDIO_SUFFIXES]
        audio = next((path for path in candidates if path.is_file()), None)
        (found if audio else missing).append(audio or music_id)
    if missing:
        raise EvaluateError(f"the store's test songs {', '.join(missing)} have no audio in {corpus_music}; give them with --music")
    if not found:
        raise EvaluateError(f"store {config.data} has no test songs; give a folder of songs with --music")
    return found


class Evaluation:
    """One agent's evaluation: performs every (method, song, seed) not cached yet, then builds the table."""

    def __init__(self, config: EvaluateConfig, client: RewardScorer, flow_client: FlowClient | None = None, progress: bool = True):
        self.config = config
        self.client = client
        self.flow_client = flow_client
        self.progress = progress
        self.env_id = resolve_env_id(config.agent)
        self.out = config.out_dir
        probe = make_dance_env(self.env_id)
        try:
            self.action_space = probe.action_space
            self.state_dim = int(np.prod(probe.observation_space.shape))
        finally:
            probe.close()
        self._loaded: dict[Path, Any] = {}
        self.failures: dict[str, str] = {}

    def songs(self, files: Sequence[Path]) -> list[Song]:
        """``files`` (`held_out_audio`) cut to ``max_seconds``, with their features (computed once, cached on disk)."""
        songs = []
        for audio in files:
            try:
                cut = cut_song(audio, self.out / "songs", self.config.max_seconds)
            except MusicError as exc:
                raise EvaluateError(f"{audio}: cannot read the song ({exc})") from exc
            music, beats = music_features(cut), beats_file_for(audio)
            if beats is None:
                songs.append(Song(audio.stem, cut, music))
            else:
                songs.append(Song(audio.stem, cut, with_reference_beats(music, beats), "reference"))
        return songs

    def run(self, methods: Sequence[Method], songs: Sequence[Song]) -> dict[Method, list[dict[str, Any]]]:
        """Results per method: one record per (checkpoint, song, seed), loaded from the cache when there."""
        jobs = [(m, s, seed) for m in methods for s in songs for seed in self.config.seeds]
        results: dict[Method, list[dict[str, Any]]] = {m: [] for m in methods}
        for method, song, seed in tqdm(jobs, desc="performing", unit="dance", disable=not self.progress):
            if method.tag in self.failures:
                continue
            path = self.out / "results" / method.tag / f"{song.name}_seed{seed}.json"
            if path.is_file():
                results[method].append(json.loads(path.read_text()))
                continue
            try:
                policy = self.policy(method, song, seed)
                performance = perform(
                    policy, self.env_id, song.audio, client=self.client, frame_size=self.config.frame_size,
                    video_size=self.config.video_size, seed=seed, progress=False,
                )
            except ServiceError:
                raise
            except Exception as exc:  # noqa: BLE001 - any policy that cannot dance is a row of the table, not a crash
                self.failures[method.tag] = f"{type(exc).__name__}: {exc}"
                continue
            record = {
                "method": method.name, "checkpoint": str(method.checkpoint) if method.checkpoint else None,
                "song": song.name, "seed": seed, **performance.scores(),
                "kinematic_beat_frames": performance.kinematic_beats().tolist(),
                "l1_to_human": self.l1_to_human(performance, song),
            }
            if self.config.videos and seed == self.config.seeds[0]:
                part = self.video_part(method, song)
                part.parent.mkdir(parents=True, exist_ok=True)
                # Written before the result, under a temporary name: a cached result always has its video.
                tmp = part.with_name(f".{part.name}.tmp.mp4")
                write_video(labelled(marked(performance), method.label), tmp)
                tmp.replace(part)
            save_json(path, record)
            results[method].append(record)
        return results

    def l1_to_human(self, performance: Performance, song: Song) -> float | None:
        """Mean over frames of the w/o RM distance (`l1_flow_distance`, px/frame at ``frame_size``) between the
        dance's flow (flow service) and the first human video of the song in the store; None without either."""
        if self.flow_client is None:
            return None
        try:
            store = Store(self.config.data)
        except StoreError:
            return None
        videos = sorted(v["video_id"] for v in store.videos() if v["music_id"] == song.name)
        if not videos:
            return None
        human = store.flows(videos[0])
        size = self.config.frame_size
        frames = np.stack([resize_frame(f, size, size) for f in performance.frames[: len(human)]])
        distances = []
        for start in range(1, len(frames), FLOW_CHUNK):
            stop = min(start + FLOW_CHUNK, len(frames))
            agent = self.flow_client.flow(frames[start - 1 : stop - 1], frames[start:stop])
            distances.append(l1_flow_distance(agent, prepare_flow(np.array(human[start:stop]), size)))
        return float(np.mean(np.concatenate(distances))) if distances else None

    def policy(self, method: Method, song: Song, seed: int) -> Any:
        """An object with SB3's ``predict`` that dances ``method`` to ``song``."""
        if method.name == "bpm":
            return BPMPolicy(self.action_space, song.music.beats, seed=seed)
        if method.name == "random":
            # Its own actions for each song: with one seed for all, every song would get the same
            # dance, and the other-song control would score that one dance again.
            return RandomPolicy(self.action_space, seed=song_seed(seed, song.name))
        model = self._loaded.get(method.checkpoint)
        if model is None:
            model = self._loaded[method.checkpoint] = load_policy(method.checkpoint, self.env_id, find_run_config(method.checkpoint))
        if model.observation_space.shape[0] == N_FEATURES + self.state_dim:
            return RawMusicPolicy(model, song.music.features)
        return model

    def video_part(self, method: Method, song: Song) -> Path:
        return self.out / "videos" / "parts" / f"{song.name}_{method.tag}.mp4"

    def side_by_side(self, methods: Sequence[Method], songs: Sequence[Song]) -> list[SongVideo]:
        """One video per song: the methods' first-seed dances next to each other, with the song."""
        written = []
        for song in tqdm(songs, desc="videos", unit="song", disable=not self.progress):
            dancing = [m for m in methods if self.video_part(m, song).is_file()]
            if dancing:
                path = hstack_videos([self.video_part(m, song) for m in dancing], song.audio, self.out / "videos" / f"{song.name}.mp4")
                written.append(SongVideo(song, path, [m.label for m in dancing]))
        return written


def other_song(songs: Sequence[Song], name: str) -> Song | None:
    """The control's song for ``name``: the next song in the list (cyclically), None when there is only one."""
    names = [s.name for s in songs]
    if len(songs) < 2:
        return None
    return songs[(names.index(name) + 1) % len(songs)]


def method_rows(method: Method, records: Sequence[dict[str, Any]], songs: Sequence[Song], failure: str | None, agent: str) -> list[TableRow]:
    """The method's own row and its other-song control row."""
    by_name = {s.name: s for s in songs}
    records = [r for r in records if r["song"] in by_name]
    # Scored here from the dance's kinematic beats, not from the cached scores: the song's beats may
    # be reference beats added since the dance was cached.
    own = [score_record(np.asarray(r["kinematic_beat_frames"]), by_name[r["song"]].music, r["frames"]) for r in records]
    controls = []
    for r in records:
        other = other_song(songs, r["song"])
        if other is not None:
            controls.append(score_record(np.asarray(r["kinematic_beat_frames"]), other.music, r["frames"]))
    status, note = "ok", ""
    if failure:
        status, note = "failed", failure
    elif not records:
        status, note = "n/a", "no performances"
    elif method.name == "bpm" and resolve_env_id(agent) == resolve_env_id("cartpole") and any(r["restarts"] for r in records):
        left = sum(bool(r["restarts"]) for r in records)
        status, note = "n/a", f"left the camera view in {left} of {len(records)} dances (as in the paper)"
    rows = [row("ours", method.label, own, status, note)]
    control_note = note if status != "ok" else ("needs two songs or more" if not controls else "scored against the next song's beats")
    rows.append(row("control", f"{method.label} vs other song", controls, status if status != "ok" else ("ok" if controls else "n/a"), control_note))
    for r in rows:
        r.method = method.name
        own_row = records and r.group == "ours"
        r.similarity_mean = float(np.mean([x["similarity_mean"] for x in records])) if own_row else None
        l1 = [x["l1_to_human"] for x in records if x.get("l1_to_human") is not None]
        r.l1_to_human_mean = float(np.mean(l1)) if own_row and l1 else None
        if own_row and r.status == "ok":
            extra = f"RM similarity {r.similarity_mean:.3f}" + (f", L1 to human flow {r.l1_to_human_mean:.3f} px/frame" if l1 else "")
            # Results cached by an older version did not count penalties: leave them out, not as zeros.
            penalised = [x["penalised_fraction"] for x in records if "penalised_fraction" in x]
            if penalised:
                r.penalised_fraction = float(np.mean(penalised))
                extra += f", penalty on {100 * r.penalised_fraction:.1f}% of steps"
            restarts = np.mean([len(x["restarts"]) for x in records])
            if restarts:
                # Each restart puts the agent back at rest: a speed minimum the policy did not dance.
                extra += f", restarted {restarts:.1f} times per dance (episode ended early)"
            r.note = f"{r.note}; {extra}" if r.note else extra
    return rows


INDEX_STYLE = """
body { font-family: sans-serif; margin: 1.5em; color: #222; background: #fff; }
table { border-collapse: collapse; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.5em; text-align: left; vertical-align: top; }
thead th { background: #eee; }
tbody.paper { color: #666; }
figure { margin: 1em 0; }
video { max-width: 100%; background: #000; }
"""


def index_page(title: str, rows: Sequence[TableRow], videos: Sequence[SongVideo], out: Path) -> str:
    """``index.html``: the table and each song's side-by-side video, linked relative to ``out``
    (the folder the page is written to), inline styles only, so the folder can be moved or served."""
    figures = []
    for video in videos:
        source = quote(video.path.relative_to(out).as_posix())
        caption = f"{video.song.name} ({video.song.beats} beats), left to right: {', '.join(video.labels)}"
        figures.append(f'<figure><video controls preload="auto" src="{source}"></video><figcaption>{html.escape(caption)}</figcaption></figure>')
    dances = "\n".join(figures) if figures else "<p>No videos (run with --videos).</p>"
    return f"""<!DOCTYPE html>
<html lang="en">
<head><meta charset="utf-8"><title>{html.escape(title)}</title><style>{INDEX_STYLE}</style></head>
<body>
<h1>{html.escape(title)}</h1>
{html_table(rows)}
<h2>The dances</h2>
<p>Marks on every frame: a red square at each music beat, a white square at each kinematic beat of the
dance, and along the bottom a green bar as long as the step's reward similarity ((s + 1) / 2 of the width).</p>
{dances}
</body>
</html>
"""


def check_policy_models(methods: Sequence[Method], info: RewardModelInfo) -> None:
    """DanceError before any dance when a policy's run recorded another reward model than ``info``
    (w/o RM policies hear raw music features, so any model scores them)."""
    for method in methods:
        if method.checkpoint is None:
            continue
        run = run_folder(method.checkpoint)
        config = find_run_config(method.checkpoint)
        if config is not None and config.reward == "l1-flow":
            continue
        problem = model_mismatch(run, info, f"policy {method.name}={method.checkpoint}")
        if problem:
            raise DanceError(problem)


def evaluate(config: EvaluateConfig, progress: bool = True) -> dict[str, Any]:
    """Perform, score and write ``table.md`` / ``table.json`` (and videos); returns the JSON table."""
    methods = ordered_methods(parse_policies(config.policies))
    audio = held_out_audio(config)  # a wrong --data or --music fails now, not after waiting for the services
    out = config.out_dir
    out.mkdir(parents=True, exist_ok=True)
    # The API key is a secret: never written into evaluate_config.json.
    claim_config(out / CONFIG_FILE, dataclasses.replace(config, api_key=None), run_only=RUN_ONLY_FIELDS)
    api_key = service_api_key(config.api_key)
    flow_client = FlowClient(config.flow_url, api_key=api_key) if config.flow_url else None
    try:
        with reward_scorer(config.reward_model, config.reward_url, api_key) as client:
            client.wait_ready(timeout=config.ready_timeout)
            if flow_client is not None:
                flow_client.wait_ready(timeout=config.ready_timeout)
            check_policy_models(methods, client.model_info())
            evaluation = Evaluation(config, client, flow_client, progress=progress)
            songs = evaluation.songs(audio)
            results = evaluation.run(methods, songs)
    finally:
        if flow_client is not None:
            flow_client.close()
    rows = paper_rows(config.agent) + dataset_rows(config.data, config.max_seconds)
    for name in dict.fromkeys(m.name for m in methods):
        pooled = [m for m in methods if m.name == name]
        failures = [f"{m.checkpoint}: {evaluation.failures[m.tag]}" for m in pooled if m.tag in evaluation.failures]
        records = [r for m in pooled for r in results[m]]
        rows += method_rows(pooled[0], records, songs, "; ".join(failures) or None, config.agent)
    videos = evaluation.side_by_side(methods, songs) if config.videos else []
    table = {
        "agent": config.agent, "env": evaluation.env_id, "songs": [s.name for s in songs], "seeds": config.seeds,
        "beats": {s.name: s.beats for s in songs},
        "max_seconds": config.max_seconds, "rows": [r.to_json() for r in rows], "videos": [str(v.path) for v in videos],
    }
    save_json(out / "table.json", table)
    title = f"{config.agent}: {len(songs)} held-out songs x {len(config.seeds)} seeds, up to {config.max_seconds:g} s each"
    referenced = sum(s.beats == "reference" for s in songs)
    if referenced:
        title += f"; scored against reference beats for {referenced} of them"
    (out / "table.md").write_text(markdown_table(rows, title))
    (out / "index.html").write_text(index_page(title, rows, videos, out))
    return table


def _int_list(text: str) -> list[int]:
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m clients.rl.evaluate",
        description=__doc__.split("\n\n")[0] + " Needs the reward service running, or --reward-model.",
        epilog="Methods: rm (Proposed w/ RM) and no-rm (Proposed w/o RM) come from --policy checkpoints; bpm and "
        "random always run. Repeating a METHOD pools its checkpoints in one row.",
    )
    default = EvaluateConfig()
    parser.add_argument("--agent", default=default.agent, help=f"the dancer: {', '.join(sorted(SHORT_NAMES))} or a gymnasium env id (default: %(default)s)")
    parser.add_argument("--policy", action="append", default=[], metavar="METHOD=CKPT", help="a trained policy zip for METHOD (rm, no-rm or any name); repeatable")
    parser.add_argument("--data", default=default.data, help="extracted store: its test songs are danced to and its test dancers are the reference row (default: %(default)s)")
    parser.add_argument("--music", help="folder of songs to dance to instead of the store's test songs (the store's train songs are left out); a song with a beats file beside it (same stem, .beats or .txt: one time in seconds per line, as `python -m dance.data.real_music` writes) is scored against those reference beats instead of the tracked ones")
    parser.add_argument("--reward-url", default=default.reward_url, help="reward service URL (default: %(default)s)")
    parser.add_argument("--reward-model", help="exported reward model folder to score with in this process instead of the reward service")
    parser.add_argument("--flow-url", help="flow service URL: when set, each dance's mean L1 flow distance to the song's human video (the w/o RM objective) is reported too")
    parser.add_argument("--api-key", help="API key of the services (default: $FLOWDANCE_API_KEY); never written to a file")
    parser.add_argument("--seeds", type=_int_list, default=default.seeds, help="comma-separated seeds; each song is danced once per seed (default: 0)")
    parser.add_argument("--max-seconds", type=float, default=default.max_seconds, help="dance to at most this many seconds of each song (default: %(default)s)")
    parser.add_argument("--frame-size", type=int, default=default.frame_size, help="frame side the reward model scores the dance at (default: %(default)s)")
    parser.add_argument("--video-size", type=int, default=default.video_size, help="side in pixels of each dance in the videos; an odd one is padded by a pixel, as H.264 needs even sides (default: %(default)s)")
    parser.add_argument("--out", help="output folder (default: demo-out/evaluate/<agent>)")
    parser.add_argument("--videos", action=argparse.BooleanOptionalAction, default=default.videos, help="write side-by-side videos with the music (default: on)")
    parser.add_argument("--ready-timeout", type=float, default=default.ready_timeout, help="seconds to wait for the reward service (default: %(default)s)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    config = EvaluateConfig(
        agent=args.agent, policies=args.policy, data=args.data, music=args.music, reward_url=args.reward_url, reward_model=args.reward_model,
        flow_url=args.flow_url, api_key=args.api_key, seeds=args.seeds, max_seconds=args.max_seconds, frame_size=args.frame_size, video_size=args.video_size, out=args.out,
        videos=args.videos, ready_timeout=args.ready_timeout,
    )
    problems = [
        "--seeds needs at least one seed" if not config.seeds else "",
        "--max-seconds must be at least 1" if not config.max_seconds >= 1 else "",
        "--frame-size and --video-size must be at least 16" if min(config.frame_size, config.video_size) < 16 else "",
    ]
    try:
        parse_policies(config.policies)
    except EvaluateError as exc:
        problems.append(str(exc))
    if any(problems):
        print("error: " + "; ".join(p for p in problems if p), file=sys.stderr)
        return 2
    try:
        table = evaluate(config)
    except (EvaluateError, DanceError, MediaError, ConfigMismatch, MusicError, MusicLibraryError, ServiceError, StoreError, gym.error.Error) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    failed = [r["label"] for r in table["rows"] if r["status"] == "failed"]
    print(f"wrote {config.out_dir}/table.md, table.json and index.html ({len(table['songs'])} songs)" + (f"; failed: {', '.join(failed)}" if failed else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
