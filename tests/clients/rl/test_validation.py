import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from stable_baselines3 import PPO

from clients.rl import train
from clients.rl.config import ConfigError, TrainConfig
from clients.rl.local_reward import LocalRewardModel
from clients.rl.music_library import LibraryTrack, MusicLibrary
from clients.rl.validation import BEST_MODEL, LOG, RandomReference, ValidationCallback, ValidationRound, validation_tracks
from dance.data.synth_music import synth_track
from flowdance_client import TrackInfo

SHORT = ["--n-envs", "4", "--vec-env", "dummy", "--frame-size", "32", "--ppo-n-steps", "64", "--batch-size", "256",
         "--ppo-n-epochs", "1", "--net-arch", "16,16", "--checkpoint-every", "256", "--validate-every", "256",
         "--validate-seconds", "2", "--validate-songs", "2"]


def _library(names):
    tracks = [LibraryTrack(TrackInfo(f"id-{name}", 100, 120.0, np.array([]), 60.0, np.array([])), Path(f"/music/{name}.wav"),
                           np.zeros((100, 4), np.float32)) for name in names]
    return MusicLibrary(tracks)


def test_validation_songs_spread_over_the_songs_sorted_by_name():
    library = _library([f"s{i:02d}" for i in reversed(range(10))])
    # linspace(0, 9, 4) = 0, 3, 6, 9
    assert [t.path.stem for t in validation_tracks(library, 4)] == ["s00", "s03", "s06", "s09"]
    assert len(validation_tracks(library, 50)) == 10


def test_a_round_within_the_penalty_limit_beats_any_round_outside_it():
    clean_low = ValidationRound(1, beat_align=0.2, penalised_fraction=0.01, qualified=True)
    clean_high = ValidationRound(2, beat_align=0.3, penalised_fraction=0.04, qualified=True)
    dirty_high = ValidationRound(3, beat_align=0.9, penalised_fraction=0.30, qualified=False)
    dirty_less = ValidationRound(4, beat_align=0.1, penalised_fraction=0.10, qualified=False)
    assert clean_low.better_than(None) and clean_low.better_than(dirty_high)
    assert not dirty_high.better_than(clean_low)
    assert clean_high.better_than(clean_low) and not clean_low.better_than(clean_high)
    assert dirty_less.better_than(dirty_high) and not dirty_high.better_than(dirty_less)


def test_bad_validation_settings_are_refused():
    with pytest.raises(ConfigError, match="validate_penalty_limit"):
        TrainConfig(validate_penalty_limit=1.5)
    with pytest.raises(ConfigError, match="validate_every"):
        TrainConfig(validate_every=-1)


def _weights(path):
    return PPO.load(path, device="cpu").policy.state_dict()


def _same(a, b):
    return all(torch.equal(a[k], b[k]) for k in a)


def test_best_model_is_the_checkpoint_of_the_best_round_and_a_resume_keeps_a_better_one(model_dir, music_dir, tmp_path):
    out = tmp_path / "run"
    args = ["cartpole", "--reward-model", str(model_dir), "--music", str(music_dir), "--out", str(out), *SHORT]
    assert train.main([*args, "--total-steps", "1024"]) == 0
    rows = [json.loads(line) for line in (out / LOG).read_text().splitlines()]
    assert [r["steps"] for r in rows] == [256, 512, 768, 1024]
    assert all(0 <= r["beat_align"] <= 1 and 0 <= r["penalised_fraction"] <= 1 and 0 <= r["beat_f1"] <= 1 for r in rows)
    assert all(-1 <= r["similarity"] <= 1 for r in rows)  # a mean of cosine similarities (NaN fails too)
    assert all(len(r["songs"]) == 2 for r in rows)
    # Each round's scalars reach TensorBoard under validation/.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = [EventAccumulator(str(p.parent)) for p in (out / "tb").rglob("events.out.tfevents.*")]
    tags = {tag for e in events for tag in e.Reload().Tags()["scalars"]}
    assert {"validation/beat_align", "validation/penalised_fraction", "validation/beat_f1_16", "validation/similarity"} <= tags
    # Worked out here from the logged scores: a round is saved when it beats every earlier one.
    best = None
    for r in rows:
        this = ValidationRound(r["steps"], r["beat_align"], r["penalised_fraction"], r["penalised_fraction"] <= 0.05)
        assert r["qualified"] == this.qualified
        assert r["saved"] == this.better_than(best)
        best = this if r["saved"] else best
    # The checkpoint callback saved the same step's weights: best_model.zip must be exactly those.
    assert _same(_weights(out / BEST_MODEL), _weights(out / "checkpoints" / f"model_{best.steps}_steps.zip"))

    # A resumed run reads the log back: a best round it cannot beat keeps its model.
    unbeatable = dict(rows[-1], steps=1024, beat_align=2.0, penalised_fraction=0.0, qualified=True, saved=True)
    with (out / LOG).open("a") as log:
        log.write(json.dumps(unbeatable) + "\n")
    kept = (out / BEST_MODEL).read_bytes()
    assert train.main(["cartpole", "--resume", "--out", str(out), "--total-steps", "1536"]) == 0
    later = [json.loads(line) for line in (out / LOG).read_text().splitlines()][len(rows) + 1:]
    assert [r["steps"] for r in later] == [1280, 1536] and not any(r["saved"] for r in later)
    assert (out / BEST_MODEL).read_bytes() == kept


def test_a_run_without_validation_writes_no_best_model_and_validation_leaves_the_training_alone(model_dir, music_dir, tmp_path):
    out = tmp_path / "plain"
    args = ["cartpole", "--reward-model", str(model_dir), "--music", str(music_dir), *SHORT[:-6], "--total-steps", "512"]
    assert train.main([*args, "--out", str(out)]) == 0
    assert not (out / BEST_MODEL).exists() and not (out / LOG).exists()
    # The rounds and the random dances (--extend-to, here with nothing to extend) dance in envs and
    # generators of their own: the policy trained beside them is the same, bit for bit.
    validated = tmp_path / "validated"
    assert train.main([*args, "--out", str(validated), *SHORT[-6:], "--extend-to", "512"]) == 0
    assert [r["steps"] for r in _rounds(validated)] == [256, 512] and "random_beat_align" in _rounds(validated)[0]
    assert _same(_weights(out / "model.zip"), _weights(validated / "model.zip"))


def _rounds(out):
    return [json.loads(line) for line in (out / LOG).read_text().splitlines()]


def test_extend_to_trains_on_a_round_at_a_time_until_the_best_round_beats_the_random_policy(model_dir, music_dir, tmp_path, capsys):
    args = ["cartpole", "--reward-model", str(model_dir), "--music", str(music_dir), *SHORT, "--total-steps", "256",
            "--extend-to", "1024"]
    out = tmp_path / "real"
    assert train.main([*args, "--out", str(out)]) == 0
    rows = _rounds(out)
    mean, std = rows[0]["random_beat_align"], rows[0]["random_beat_align_std"]
    assert 0 < mean <= 1 and std > 0 and all((r["random_beat_align"], r["random_beat_align_std"]) == (mean, std) for r in rows)
    reference = mean + 2 * std
    # Worked out from the log: a round at a time past 256 steps, stopping after the first round at
    # which the best so far is qualified and above the random dances' mean + 2 std, or at 1024 steps.
    expected, best = [], None
    for steps in (256, 512, 768, 1024):
        expected.append(steps)
        row = next(r for r in rows if r["steps"] == steps)
        this = ValidationRound(steps, row["beat_align"], row["penalised_fraction"], row["qualified"])
        best = this if this.better_than(best) else best
        if best.qualified and best.beat_align > reference:
            break
    assert [r["steps"] for r in rows] == expected

    def reference_at(value):
        def prepare(self):
            ready = self._env is not None
            prepare.original(self)
            if not ready:
                self.random = RandomReference(value, 0.0)
        prepare.original = ValidationCallback.prepare
        return prepare

    # No dance reaches a BeatAlign above 1: the run trains on to --extend-to and no further.
    capsys.readouterr()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(ValidationCallback, "prepare", reference_at(1.5))
        assert train.main([*args, "--out", str(tmp_path / "never")]) == 0
    assert [r["steps"] for r in _rounds(tmp_path / "never")] == [256, 512, 768, 1024]
    printed = "".join(capsys.readouterr())
    assert printed.count("training on (--extend-to 1024)") == 3 and "warning: at 1024 steps the best validation BeatAlign" in printed
    assert PPO.load(tmp_path / "never" / "model.zip", device="cpu").num_timesteps == 1024
    # Every dance beats a reference below 0: the run stops at --total-steps.
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(ValidationCallback, "prepare", reference_at(-1.0))
        assert train.main([*args, "--out", str(tmp_path / "beaten")]) == 0
    assert [r["steps"] for r in _rounds(tmp_path / "beaten")] == [256]


def _reference_at(value):
    """ValidationCallback.prepare, with random dances whose bar is ``value`` (the real ones are danced too)."""
    original = ValidationCallback.prepare

    def prepare(self):
        ready = self._env is not None
        original(self)
        if not ready:
            self.random = RandomReference(value, 0.0)
    return prepare


def _best(folder):
    best = None
    for r in _rounds(folder):
        this = ValidationRound(r["steps"], r["beat_align"], r["penalised_fraction"], r["qualified"])
        best = this if this.better_than(best) else best
    return best


def test_seed_retries_train_the_next_seeds_afresh_and_keep_the_try_with_the_best_round(model_dir, music_dir, tmp_path, capsys):
    args = ["cartpole", "--reward-model", str(model_dir), "--music", str(music_dir), *SHORT, "--total-steps", "256",
            "--extend-to", "512"]
    out = tmp_path / "retried"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(ValidationCallback, "prepare", _reference_at(1.5))  # no dance gets above 1
        capsys.readouterr()
        assert train.main([*args, "--out", str(out), "--seed-retries", "2"]) == 0
        printed = "".join(capsys.readouterr())
        # A retry is a fresh run of the next seed: the same weights as that seed trained on its own.
        assert train.main([*args, "--out", str(tmp_path / "seed1"), "--seed", "1"]) == 0
    assert "training again from scratch with --seed 1 (1 retries left" in printed
    assert "training again from scratch with --seed 2 (0 retries left" in printed
    assert printed.count("warning: at 512 steps") == 1
    # Three tries, each trained to --extend-to; worked out from their logs: the try whose best round
    # beats the others' (the last try wins ties) is in out, the other two are set aside by seed.
    folders = {int(yaml.safe_load((f / "config.yaml").read_text())["seed"]): f
               for f in [out, *(out / "below-chance").iterdir()]}
    assert sorted(folders) == [0, 1, 2]
    assert sorted(f.name for f in (out / "below-chance").iterdir()) == sorted(f"seed-{s}" for s in folders if folders[s] != out)
    for folder in folders.values():
        assert [r["steps"] for r in _rounds(folder)] == [256, 512]
        assert PPO.load(folder / "model.zip", device="cpu").num_timesteps == 512
    kept = 2
    for seed in (0, 1):
        if _best(folders[seed]).better_than(_best(folders[kept])):
            kept = seed
    assert folders[kept] == out
    assert _same(_weights(folders[1] / "model.zip"), _weights(tmp_path / "seed1" / "model.zip"))

    # A try that beats its random dances ends the retries: no run is set aside.
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(ValidationCallback, "prepare", _reference_at(-1.0))
        assert train.main([*args, "--out", str(tmp_path / "first"), "--seed-retries", "2"]) == 0
    assert [r["steps"] for r in _rounds(tmp_path / "first")] == [256] and not (tmp_path / "first" / "below-chance").exists()


def test_a_retry_stopped_before_its_first_checkpoint_resumes_from_scratch(model_dir, music_dir, tmp_path, capsys):
    # As set_aside leaves it, with the next try's config saved and one round logged before any checkpoint.
    out = tmp_path / "run"
    args = ["cartpole", "--reward-model", str(model_dir), "--music", str(music_dir), *SHORT, "--total-steps", "256",
            "--extend-to", "256", "--checkpoint-every", "100000"]
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(ValidationCallback, "prepare", _reference_at(-1.0))
        assert train.main([*args, "--out", str(tmp_path / "seed0")]) == 0
        assert train.main([*args, "--out", str(tmp_path / "seed1"), "--seed", "1"]) == 0
        (out / "below-chance").mkdir(parents=True)
        shutil.copytree(tmp_path / "seed0", out / "below-chance" / "seed-0")
        for name in ("config.yaml", LOG, BEST_MODEL):
            shutil.copy(tmp_path / "seed1" / name, out / name)
        capsys.readouterr()
        assert train.main(["cartpole", "--resume", "--out", str(out)]) == 0
    assert "no checkpoint yet of the try with --seed 1: it starts from scratch" in "".join(capsys.readouterr())
    assert _rounds(out) == _rounds(tmp_path / "seed1")  # the old round was cleared, not kept beside the new one
    assert _same(_weights(out / "model.zip"), _weights(tmp_path / "seed1" / "model.zip"))
    # Without --resume, a folder with runs set aside is another run's.
    shutil.copytree(out / "below-chance", tmp_path / "aside-only" / "below-chance")
    assert train.main([*args, "--out", str(tmp_path / "aside-only")]) == 1
    assert "already holds a run (below-chance)" in "".join(capsys.readouterr())


def test_seed_retries_need_random_dances_to_beat():
    with pytest.raises(ConfigError, match="seed_retries"):
        TrainConfig(seed_retries=1)
    with pytest.raises(ConfigError, match="seed_retries"):
        TrainConfig(total_steps=1000, extend_to=2000, validate_every=100, seed_retries=-1)
    assert TrainConfig(total_steps=1000, extend_to=2000, validate_every=100, seed_retries=2).seed_retries == 2


def test_extend_to_needs_validation_rounds_and_a_target_past_total_steps():
    with pytest.raises(ConfigError, match="extend_to"):
        TrainConfig(total_steps=1000, extend_to=500, validate_every=100)
    with pytest.raises(ConfigError, match="extend_to"):
        TrainConfig(total_steps=1000, extend_to=2000)
    assert TrainConfig(total_steps=1000, extend_to=2000, validate_every=100).extend_to == 2000


def test_held_out_validation_songs_are_danced_and_never_trained_on(model_dir, music_dir, tmp_path):
    held_out = tmp_path / "held-out"
    held_out.mkdir()
    shutil.copy(music_dir / "mBR0.wav", held_out / "copy-of-mBR0.wav")  # the same audio under another name
    synth_track(held_out / "mHO2.wav", 120.0, "HO", 6.0, seed=3)
    config = TrainConfig(music=str(music_dir), store=str(tmp_path / "no-store"), validate_music=str(held_out), validate_every=256)
    with LocalRewardModel(model_dir) as client:
        validation, training = train.load_validation_library(config, client, train.load_library(config, client), train.validation_songs(config))
        assert sorted(t.path.name for t in validation.tracks.values()) == ["copy-of-mBR0.wav", "mHO2.wav"]
        assert [t.path.name for t in training.tracks.values()] == ["mPO1.wav"]  # mBR0 is held out by its content
        assert [track_id for track_id, _ in training.episodes()] == list(training.tracks)

        # A run dances the held-out songs in its rounds.
        out = tmp_path / "run"
        args = ["cartpole", "--reward-model", str(model_dir), "--music", str(music_dir), "--out", str(out), *SHORT,
                "--validate-music", str(held_out), "--total-steps", "256"]
        assert train.main(args) == 0
        rows = [json.loads(line) for line in (out / LOG).read_text().splitlines()]
        assert [sorted(r["songs"]) for r in rows] == [["copy-of-mBR0.wav", "mHO2.wav"]]

        lone = tmp_path / "lone"
        lone.mkdir()
        shutil.copy(music_dir / "mPO1.wav", lone / "mPO1.wav")
        only_po = TrainConfig(music=str(lone), store=str(tmp_path / "no-store"), validate_music=str(music_dir), validate_every=256)
        with pytest.raises(train.TrainError, match="none is left to train on"):
            train.load_validation_library(only_po, client, train.load_library(only_po, client), train.validation_songs(only_po))
        # Without validation rounds the folder changes nothing: every song is trained on.
        no_rounds = TrainConfig(music=str(music_dir), store=str(tmp_path / "no-store"), validate_music=str(held_out))
        library = train.load_library(no_rounds, client)
        assert train.load_validation_library(no_rounds, client, library, train.validation_songs(no_rounds)) == (library, library)
    assert train.main([*args[:-4], "--validate-music", str(tmp_path / "missing"), "--total-steps", "256", "--out", str(tmp_path / "r2")]) == 1
