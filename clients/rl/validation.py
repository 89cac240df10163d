"""Keep the checkpoint that dances best on validation songs: ``best_model.zip`` beside ``model.zip``.

A dance run's later checkpoints are not always its best (a UR5e run's BeatAlign on training songs
went 0.277, 0.349, 0.338, 0.314 over 250k-400k steps), so, as RL Zoo keeps ``best_model.zip``,
every ``validate_every`` env steps the policy dances the first ``validate_seconds`` of
``validate_songs`` songs, deterministically from the same start, and the checkpoint with the
highest mean BeatAlign among those that keep the penalised fraction of steps (UR5e: a link below
the base) within ``validate_penalty_limit`` is saved. The songs are held-out ones (``--validate-music``,
a folder the policy is not trained on) or else training songs; the test split (`clients.rl.evaluate`'s
table) is never danced here, so that table stays a test. A round also scores the reward model's
similarity of the dance, the reward the policy is trained on, beside the beat metrics it is judged by.

Each round is a line of ``validation.jsonl`` in the run folder; a resumed run reads it back so a
worse checkpoint never replaces the best one.

With ``random_dances`` (``--extend-to``), the same songs are first danced that many times by
`RandomPolicy` (the evaluation table's random row), and `ValidationCallback.beats_random` says
whether the best round is above `RandomReference.bar`: the random dances' mean BeatAlign plus
`RANDOM_MARGIN` standard deviations of it, so that a checkpoint that is the luckiest of a few
random-level ones does not pass for a dance. 250k PPO steps of CartPole do not always get there:
on the demo's corpus two of four runs (two PPO seeds, two reward models that differ only in their
float sums) ended at the random dances' level, with test tables at or below the random policy;
trained on, one passed 50k steps later and the other did not by 500k (README, "What `make demo`
does").
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from tqdm import tqdm

from clients.rl.baselines import RandomPolicy, song_seed
from clients.rl.envs import make_dance_env
from clients.rl.music_library import LibraryTrack, MusicLibrary
from clients.rl.rollouts import Rollout, frame_similarity, rollout
from clients.rl.table import score_record
from dance.metrics import kinematic_beats
from dance.music import FPS, MusicFeatures, music_features
from flowdance_client import RewardScorer

BEST_MODEL = "best_model.zip"
LOG = "validation.jsonl"
RANDOM_DANCES = 8
"""Random dances of the validation songs, each a mean over the songs, that `RandomReference` rests on
(they cost as much as 8 rounds: 30 s for CartPole's 5 x 20 s songs, over half an hour for a UR5e's)."""
RANDOM_MARGIN = 2.0
"""Standard deviations of a random dance's BeatAlign that the best round must be above their mean."""


@dataclass(frozen=True)
class RandomReference:
    """Mean and standard deviation (ddof 1) of the mean BeatAlign of `RANDOM_DANCES` random dances of the validation songs."""

    mean: float
    std: float

    @property
    def bar(self) -> float:
        """The BeatAlign a round must be above to dance better than chance: ``mean + RANDOM_MARGIN * std``."""
        return self.mean + RANDOM_MARGIN * self.std

    def beaten_by(self, best: ValidationRound | None) -> bool:
        """Whether ``best`` (a run's best round) is within the penalty limit and above `bar`."""
        return best is not None and best.qualified and best.beat_align > self.bar

    def shortfall(self, best: ValidationRound | None) -> str:
        """Why `beaten_by` is False, in words, for the run's log."""
        said = f"{best.beat_align:.3f}" if best is not None and best.qualified else "none within the penalty limit"
        return f"the best validation BeatAlign ({said}) is not above random dances' {self.bar:.3f}"


def validation_tracks(library: MusicLibrary, count: int) -> list[LibraryTrack]:
    """``count`` tracks spread evenly over the library's tracks sorted by file name (all when fewer)."""
    tracks = sorted(library.tracks.values(), key=lambda track: track.path.name)
    if count >= len(tracks):
        return tracks
    return [tracks[i] for i in np.linspace(0, len(tracks) - 1, count).round().astype(int)]


@dataclass(frozen=True)
class ValidationRound:
    """One round at ``steps``: mean BeatAlign, penalised fraction, Beat F1@1/16 and reward-model similarity over the validation songs."""

    steps: int
    beat_align: float
    penalised_fraction: float
    qualified: bool
    beat_f1: float = float("nan")  # these two are not in the logs of runs from before they were recorded
    similarity: float = float("nan")

    def better_than(self, other: ValidationRound | None) -> bool:
        """Qualified rounds beat unqualified ones; then higher BeatAlign, or (both unqualified) fewer penalties."""
        if other is None:
            return True
        if self.qualified != other.qualified:
            return self.qualified
        if self.qualified:
            return self.beat_align > other.beat_align
        return self.penalised_fraction < other.penalised_fraction


def best_round(run: Path) -> ValidationRound | None:
    """The best round logged in the run folder ``run`` whose `BEST_MODEL` it is; None without one."""
    log, best = run / LOG, None
    if log.is_file() and (run / BEST_MODEL).is_file():
        for line in log.read_text().splitlines():
            row = json.loads(line)
            done = ValidationRound(row["steps"], row["beat_align"], row["penalised_fraction"], row["qualified"])
            if done.better_than(best):
                best = done
    return best


class ValidationCallback(BaseCallback):
    """Dances the validation songs every ``every`` env steps and saves the best policy in ``out``.

    ``tracks``: validation tracks of ``library`` (`validation_tracks`), registered with ``client``, the
    run's reward, which scores each dance's similarity; ``env_id`` and ``frame_size`` as the run's envs;
    ``seconds`` of each song from its start; ``penalty_limit`` the largest penalised fraction of steps
    a saved checkpoint may have; ``random_dances`` (`RANDOM_DANCES` for `beats_random`, 0 for none)
    random dances of the songs that `random` rests on, unless ``random`` is given: the reference an
    earlier run danced on the same songs (their seeds do not depend on the run's).
    """

    def __init__(self, library: MusicLibrary, tracks: list[LibraryTrack], client: RewardScorer, env_id: str, frame_size: int,
                 every: int, seconds: float, penalty_limit: float, out: Path, env_options: dict[str, Any] | None = None,
                 random_dances: int = 0, random: RandomReference | None = None):
        super().__init__()
        self.library, self.client, self.every, self.penalty_limit, self.out = library, client, every, penalty_limit, out
        self.songs = [(track, min(track.frames, int(seconds * FPS) + 1)) for track in tracks]
        self.env_id, self.frame_size, self.env_options = env_id, frame_size, env_options
        self.best: ValidationRound | None = None
        self._music: dict[str, MusicFeatures] = {}
        self._env: gym.Env | None = None
        self.random_dances = random_dances
        self.random = random
        self._last = 0

    def _on_training_start(self) -> None:
        self._last = self.num_timesteps
        self.prepare()

    def prepare(self) -> None:
        """Read back a resumed run's rounds, load the songs, and dance them at random for `random`;
        once per callback (a run extended by ``--extend-to`` starts training again)."""
        if self._env is not None:
            return
        self.best = best_round(self.out)
        for track, _ in self.songs:
            self._music[track.info.track_id] = music_features(track.path)
        self._env = make_dance_env(self.env_id, tracks=[(track.info.track_id, frames) for track, frames in self.songs],
                                   frame_size=self.frame_size, env_options=self.env_options)
        if not self.random_dances or self.random is not None:
            return
        # Seeded by dance and song as evaluate seeds its random row, in generators of their own:
        # the training's draws are untouched.
        dances = [np.mean([self._beat_scores(RandomPolicy(self._env.action_space, seed=song_seed(k, track.path.name)),
                                             track, frames)[0]["align"] for track, frames in self.songs])
                  for k in range(self.random_dances)]
        self.random = RandomReference(float(np.mean(dances)), float(np.std(dances, ddof=1)))
        tqdm.write(f"validation songs danced by a random policy {self.random_dances} times: BeatAlign {self.random.mean:.3f} "
                   f"± {self.random.std:.3f}; a round dances better than chance above {self.random.bar:.3f}")

    def beats_random(self) -> bool:
        """Whether the best round so far (a resumed run's too: `prepare` reads them back) is within
        the penalty limit and has a BeatAlign above the random dances' `RandomReference.bar`."""
        self.prepare()
        if self.random is None:
            raise RuntimeError("beats_random needs the random dances: give the callback random_dances")
        return self.random.beaten_by(self.best)

    def _beat_scores(self, policy: Any, track: LibraryTrack, frames: int) -> tuple[dict[str, float], np.ndarray, Rollout]:
        """``policy`` dancing the first ``frames`` of ``track`` from the round's start: its beat
        scores (`score_record`'s ``beat``), the frames ``(T, H, W, 3)`` and the rollout."""
        run = rollout(policy, self._env, self.library, track.info.track_id, frames, seed=0)
        video = np.stack(run.frames)
        speed, _ = run.speed(video)
        return score_record(kinematic_beats(speed), self._music[track.info.track_id], frames)["beat"], video, run

    def _on_step(self) -> bool:
        if self.num_timesteps - self._last >= self.every:
            self._last = self.num_timesteps
            self.validate()
        return True

    def validate(self) -> ValidationRound:
        """Dance every validation song now; save the policy as `BEST_MODEL` if it is the best yet."""
        beat_aligns, beat_f1s, similarities, penalised, steps = [], [], [], 0, 0
        for track, frames in self.songs:
            beat, video, run = self._beat_scores(self.model, track, frames)
            beat_aligns.append(beat["align"])
            beat_f1s.append(beat["f1_16"])
            # Each step's similarity as the training reward scored it, so a song weighs by its length.
            similarities.append(frame_similarity(self.client, video, track.info.track_id))
            penalised, steps = penalised + run.penalised, steps + frames - 1
        fraction = penalised / max(steps, 1)
        done = ValidationRound(int(self.num_timesteps), float(np.mean(beat_aligns)), fraction, fraction <= self.penalty_limit,
                               float(np.mean(beat_f1s)), float(np.concatenate(similarities).mean()))
        saved = done.better_than(self.best)
        if saved:
            self.best = done
            self.model.save(self.out / BEST_MODEL)
        reference = {} if self.random is None else {"random_beat_align": self.random.mean, "random_beat_align_std": self.random.std}
        with (self.out / LOG).open("a") as log:
            log.write(json.dumps({**done.__dict__, "saved": saved, **reference, "songs": [t.path.name for t, _ in self.songs]}) + "\n")
        self.logger.record("validation/beat_align", done.beat_align)
        self.logger.record("validation/penalised_fraction", fraction)
        self.logger.record("validation/beat_f1_16", done.beat_f1)
        self.logger.record("validation/similarity", done.similarity)
        chance = "" if self.random is None else f" (chance {self.random.bar:.3f})"
        tqdm.write(f"validation at {done.steps} steps: BeatAlign {done.beat_align:.3f}{chance}, Beat F1@1/16 {done.beat_f1:.3f}, "
                   f"similarity {done.similarity:.3f}, {100 * fraction:.1f} % of steps "
                   f"penalised{' -> ' + BEST_MODEL if saved else ''}")
        return done

    def close(self) -> None:
        """Close the validation env; the run calls this once it has trained for the last time."""
        if self._env is not None:
            self._env.close()
            self._env = None
