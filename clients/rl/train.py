"""Teach an agent to dance: ``python -m clients.rl.train cartpole|ur5|--env <gym id>``.

The reward comes from the reward service alone (paper §3.2): envs run in worker processes, one
`DanceRewardVecEnv` in this process asks the service for all envs' similarities once per step
(or, with ``--reward-model``, the same reward model scores them here, with no services).
PPO for discrete actions, SAC for continuous ones. Writes into ``--out``: ``config.yaml``,
``checkpoints/model_<steps>_steps.zip`` (+ SAC replay buffer), TensorBoard logs in ``tb/`` and
the final ``model.zip``; with ``--validate-every``, ``best_model.zip`` and ``validation.jsonl``;
with ``--seed-retries``, the runs it set aside in ``below-chance/seed-<seed>/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import re
import shutil
import signal
import sys
import time
import types
import typing
from collections import deque
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import yaml
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.type_aliases import TrainFrequencyUnit
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecMonitor
from tqdm import tqdm

from clients.rl.algorithms import ALGORITHM_CLASSES, algorithm_for
from clients.rl.config import CONFIG_FILE, PRESETS, UR5E_RECOVERY_STARTS, ConfigError, TrainConfig, load_yaml, resolve_preset, service_api_key
from clients.rl.deferred_rewards import use_deferred_rewards
from clients.rl.envs import SHORT_NAMES, UR5E_ID, make_dance_env, resolve_env_id
from clients.rl.l1_flow_reward import make_l1_flow_wrapper
from clients.rl.local_reward import reward_scorer
from clients.rl.model_identity import model_mismatch, record_model
from clients.rl.music_library import MusicLibrary, MusicLibraryError, audio_files, keep_split
from clients.rl.reward_wrapper import DanceRewardVecEnv
from clients.rl.validation import BEST_MODEL, LOG, RANDOM_DANCES, RandomReference, ValidationCallback, ValidationRound, best_round, validation_tracks
from dance import usable_cores
from dance.data.store import StoreError
from flowdance_client import FlowClient, RewardScorer, ServiceError

ACTIVATIONS = {"gelu": torch.nn.GELU, "relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}
CHECKPOINT = re.compile(r"^model_(\d+)_steps\.zip$")
BELOW_CHANCE = "below-chance"
"""Subfolder of ``--out`` where ``--seed-retries`` sets aside the runs that ended below their random dances."""
RECENT = 1000
"""Steps the logged similarity and penalty are averaged over."""


class TrainError(RuntimeError):
    """A problem the user can fix (bad env, nothing to resume); reported without a traceback."""


def connect(config: TrainConfig) -> tuple[RewardScorer, FlowClient | None]:
    """Clients of the services, once they answer ready (`ServiceUnavailable` otherwise), or the
    reward model loaded here with ``reward_model`` (which the config allows only without a flow URL)."""
    api_key = service_api_key(config.api_key)
    reward = reward_scorer(config.reward_model, config.reward_url, api_key, threads=config.reward_threads)
    reward.wait_ready(timeout=config.ready_timeout)
    flow = None
    if config.flow_url:
        flow = FlowClient(config.flow_url, api_key=api_key)
        flow.wait_ready(timeout=config.ready_timeout)
    return reward, flow


def training_songs(config: TrainConfig) -> list[Path]:
    """The audio files of ``--music`` (the train split when the store says which those are)."""
    files = audio_files(config.music)
    if config.music_split is not None:
        files = keep_split(files, config.store, config.music_split)
    return files


def validation_songs(config: TrainConfig) -> list[Path] | None:
    """The audio files of ``--validate-music`` when the run has validation rounds that dance them."""
    if not config.validate_music or not config.validate_every or config.reward == "l1-flow":
        return None
    try:
        return audio_files(config.validate_music)
    except MusicLibraryError as exc:
        raise MusicLibraryError(f"--validate-music: {exc}") from exc


def load_library(config: TrainConfig, client: RewardScorer, songs: list[Path] | None = None) -> MusicLibrary:
    """Register the configured songs (the train split when the store says which those are);
    ``songs``: `training_songs` already listed."""
    return MusicLibrary.register(client, training_songs(config) if songs is None else songs)


def load_validation_library(config: TrainConfig, client: RewardScorer, library: MusicLibrary, files: list[Path] | None) -> tuple[MusicLibrary, MusicLibrary]:
    """The songs the validation rounds dance and the training songs less any of them; ``files``:
    `validation_songs` (None when the rounds dance no --validate-music).

    Without those the rounds dance ``library`` itself (the training songs); with them, the
    held-out folder's songs, and a song in both folders (the same audio: the same track id) is
    not trained on, so that the rounds measure songs the policy never heard.
    """
    if files is None:
        if config.validate_music:
            tqdm.write("note: --validate-music has no effect: this run has no validation rounds")
        return library, library
    try:
        held_out = MusicLibrary.register(client, files)
    except MusicLibraryError as exc:
        raise MusicLibraryError(f"--validate-music: {exc}") from exc
    shared = library.tracks.keys() & held_out.tracks.keys()
    if shared:
        if shared == library.tracks.keys():
            raise TrainError(f"every --music song is also in --validate-music {config.validate_music}: none is left to train on")
        library = MusicLibrary([t for track_id, t in library.tracks.items() if track_id not in shared])
        tqdm.write(f"note: {len(shared)} of the --validate-music songs are also in --music; they are not trained on")
    return held_out, library


def make_vec_env(config: TrainConfig, library: MusicLibrary, client: RewardScorer, flow: FlowClient | None) -> VecEnv:
    """``n_envs`` dancers (in subprocesses unless ``vec_env`` is dummy) under the reward wrapper."""
    make = functools.partial(
        make_dance_env, config.env, tracks=library.episodes(), frame_size=config.frame_size, max_steps=config.max_episode_steps,
        env_options={"recovery_starts": config.recovery_starts} if config.recovery_starts else None,
    )
    try:
        probe = make()  # fail here, with a clear message, rather than inside a worker
    except (gym.error.Error, ValueError) as exc:
        raise TrainError(f"cannot make env {config.env!r}: {exc}") from exc
    overlap = config.overlap_reward and algorithm_for(config, probe.action_space) == "ppo"
    probe.close()
    vec_cls = SubprocVecEnv if config.vec_env == "subproc" and config.n_envs > 1 else DummyVecEnv
    venv = vec_cls([make] * config.n_envs)
    venv.seed(config.seed)
    if config.reward == "l1-flow":
        try:
            return VecMonitor(make_l1_flow_wrapper(venv, flow, config.store, library, seed=config.seed))
        except (StoreError, ValueError) as exc:
            venv.close()
            raise TrainError(f"--reward l1-flow: {exc}") from exc
    if overlap:  # the wrapper books the episode returns when they are scored (VecMonitor would see the placeholders)
        return DanceRewardVecEnv(venv, client, library, flow_client=flow, overlap=True, transport=config.stream_transport)
    return VecMonitor(DanceRewardVecEnv(venv, client, library, flow_client=flow, transport=config.stream_transport))


def take_deferred_rewards(model: BaseAlgorithm, venv: VecEnv) -> BaseAlgorithm:
    """``model``, whose rollout buffer takes its rewards from ``venv``'s worker when the venv
    scores them there (``overlap_reward``); unchanged otherwise."""
    deferred = getattr(venv, "deferred", None)
    if deferred is not None:
        use_deferred_rewards(model, deferred)
    return model


def make_model(config: TrainConfig, venv: VecEnv, algo: str) -> BaseAlgorithm:
    """A fresh PPO or SAC with the config's hyperparameters and a GELU MLP policy."""
    common = dict(
        policy="MlpPolicy",
        env=venv,
        learning_rate=config.learning_rate,
        batch_size=config.batch_size,
        gamma=config.gamma,
        policy_kwargs=dict(net_arch=list(config.net_arch), activation_fn=ACTIVATIONS[config.activation]),
        tensorboard_log=str(config.out_dir / "tb"),
        seed=config.seed,
        device=config.device,
        verbose=0,
    )
    if algo == "ppo":
        cls, own = PPO, dict(n_steps=config.ppo_n_steps, n_epochs=config.ppo_n_epochs)
    else:
        cls, own = SAC, dict(buffer_size=config.sac_buffer_size, learning_starts=config.sac_learning_starts,
                             train_freq=config.sac_train_freq, gradient_steps=config.sac_gradient_steps)
    arguments = {**common, **own, **config.hyperparams}
    try:
        model = cls(**arguments)
    except TypeError as exc:
        raise ConfigError(f"--hyperparams: {cls.__name__} does not take them as given ({exc})") from exc
    return take_deferred_rewards(model, venv)


def latest_checkpoint(out: Path) -> Path | None:
    """The checkpoint with the most steps in ``out/checkpoints``, or None."""
    found = [(int(m.group(1)), p) for p in (out / "checkpoints").glob("model_*_steps.zip") if (m := CHECKPOINT.match(p.name))]
    return max(found)[1] if found else None


class UpdateThreads(BaseCallback):
    """PPO's update on ``update`` torch threads, its rollouts on ``rollout``: while a rollout is
    collected the policy's small forward passes share the cores with the simulators and the reward
    (and more threads cost them more than they gain), but nothing else runs during the update,
    whose minibatches are large enough to use every core (1.4-1.6x faster on 2 cores than on one)."""

    def __init__(self, rollout: int, update: int) -> None:
        super().__init__()
        self.rollout, self.update = rollout, update

    def _on_rollout_start(self) -> None:
        torch.set_num_threads(self.rollout)

    def _on_rollout_end(self) -> None:
        torch.set_num_threads(self.update)

    def _on_training_end(self) -> None:
        torch.set_num_threads(self.rollout)

    def _on_step(self) -> bool:
        return True


def update_threads(config: TrainConfig) -> int:
    """The torch threads of PPO's updates: ``config.update_threads``, or every core this process may use."""
    return config.update_threads or usable_cores()


class DanceProgress(BaseCallback):
    """tqdm bar over env steps, and TensorBoard scalars of the dance reward's parts.

    Logs ``dance/similarity``, ``dance/penalty`` and ``dance/reward_scale`` (means over the last
    `RECENT` env steps); SB3 itself logs the episode reward (``rollout/ep_rew_mean``) and
    steps/s (``time/fps``).
    """

    def __init__(self) -> None:
        super().__init__()
        # The info dicts themselves: with overlap_reward a step's ``dance`` is filled in a step later.
        self.recent: deque[dict[str, float]] = deque(maxlen=RECENT)
        self._bar: tqdm | None = None
        self._start = 0.0

    def _on_training_start(self) -> None:
        # learn()'s target (--total-steps, or the end of an --extend-to round) as it reaches it.
        total = learn_end(self.model, self.locals["total_timesteps"])
        self._bar = tqdm(total=total, initial=self.num_timesteps, unit="step", desc="training", dynamic_ncols=True)
        self._start = time.monotonic()

    def _on_step(self) -> bool:
        self.recent.extend(info.get("dance", info.get("l1_flow", {})) for info in self.locals["infos"])
        self._bar.update(self.training_env.num_envs)
        if self.n_calls % 50 == 0 and (similarity := self.mean("similarity")) is not None:
            self._bar.set_postfix(similarity=f"{similarity:.3f}", refresh=False)
        return True

    def mean(self, key: str) -> float | None:
        """Mean of ``key`` over the recent steps that have it (None if none has)."""
        values = [parts[key] for parts in self.recent if key in parts]
        return float(np.mean(values)) if values else None

    def _on_rollout_end(self) -> None:
        for key in ("similarity", "penalty", "reward_scale", "distance"):
            if (value := self.mean(key)) is not None:
                self.logger.record(f"dance/{key}", value)

    def _on_training_end(self) -> None:
        self._bar.close()


def learn_end(model: BaseAlgorithm, target: int) -> int:
    """The env step at which ``model.learn`` stops for a ``target`` of ``total_timesteps``: it
    collects whole chunks until it is there, a rollout of ``n_steps`` per env (PPO) or ``train_freq``
    steps per env (SAC), so 250k PPO steps of 8 x 2048 end at 262,144."""
    if isinstance(model, OnPolicyAlgorithm):
        chunk = model.n_steps * model.n_envs
    elif isinstance(model, OffPolicyAlgorithm) and model.train_freq.unit == TrainFrequencyUnit.STEP:
        chunk = model.train_freq.frequency * model.n_envs
    else:  # a chunk of whole episodes: no telling
        return target
    start = model.num_timesteps
    return start + max(0, -(-(target - start) // chunk)) * chunk


class KeepLatestReplayBuffer(CheckpointCallback):
    """SB3's checkpoints, keeping only the newest replay buffer: each copy of a full SAC buffer
    takes gigabytes (3M transitions of a 539-d observation: ~13 GB), and --resume reads only the newest."""

    def _on_step(self) -> bool:
        keep = super()._on_step()
        if self.save_replay_buffer and self.n_calls % self.save_freq == 0:
            remove_replay_buffers(Path(self.save_path), keep=Path(self._checkpoint_path("replay_buffer_", extension="pkl")).name)
        return keep


def remove_replay_buffers(folder: Path, keep: str | None = None) -> None:
    """Delete the replay buffers saved in ``folder`` but the one named ``keep``."""
    for old in folder.glob("model_replay_buffer_*_steps.pkl"):
        if old.name != keep:
            old.unlink()


def check_out_folder(out: Path, resume: bool) -> None:
    """Refuse to start a new run over an earlier one's files (it would mix their checkpoints)."""
    if resume or not out.exists():
        return
    earlier = [name for name in (CONFIG_FILE, "model.zip", "checkpoints", BELOW_CHANCE) if (out / name).exists()]
    if earlier:
        raise TrainError(f"{out} already holds a run ({', '.join(earlier)}): continue it with --resume, "
                         "or give another --out")


def save_interrupted(model: BaseAlgorithm, out: Path, algo: str, with_buffer: bool) -> Path:
    """A checkpoint of the model where Ctrl-C stopped it (and its replay buffer), for --resume."""
    path = out / "checkpoints" / f"model_{model.num_timesteps}_steps.zip"
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    if algo == "sac" and with_buffer:
        remove_replay_buffers(path.parent)
        model.save_replay_buffer(path.parent / f"model_replay_buffer_{model.num_timesteps}_steps.pkl")
    return path


@dataclasses.dataclass(frozen=True)
class TrainOutcome:
    """What one run (one seed) came to: its ``final`` model, its env ``steps``, the random dances'
    ``reference`` when ``--extend-to`` danced them, and its ``best`` validation round."""

    final: Path
    steps: int
    reference: RandomReference | None
    best: ValidationRound | None

    @property
    def below_chance(self) -> bool:
        """Whether the run was measured against random dances and its best round is not above them."""
        return self.reference is not None and not self.reference.beaten_by(self.best)


def _aside(out: Path, seed: int) -> Path:
    return out / BELOW_CHANCE / f"seed-{seed}"


def _move_run(source: Path, target: Path) -> None:
    """Move every entry of ``source`` but `BELOW_CHANCE` into the folder ``target``."""
    for entry in source.iterdir():
        if entry.name != BELOW_CHANCE:
            entry.rename(target / entry.name)


def set_aside(out: Path, seed: int) -> Path:
    """Move the run in ``out`` (all but `BELOW_CHANCE`) into ``out/below-chance/seed-<seed>/``; returns that folder."""
    aside = _aside(out, seed)
    if aside.exists():
        raise TrainError(f"{aside} already holds a run set aside: move it away, or give another --out")
    aside.mkdir(parents=True)
    _move_run(out, aside)
    return aside


def keep_best_try(out: Path, seed: int) -> int:
    """Of the run in ``out`` (seed ``seed``) and those set aside in `BELOW_CHANCE`, move the one whose
    best validation round is best into ``out`` (the one there wins ties); returns its seed."""
    seeds = sorted(int(folder.name.removeprefix("seed-")) for folder in (out / BELOW_CHANCE).glob("seed-*"))
    best_seed, best = seed, best_round(out)
    for other in seeds:
        this = best_round(_aside(out, other))
        if this is not None and this.better_than(best):
            best_seed, best = other, this
    if best_seed != seed:
        set_aside(out, seed)
        _move_run(_aside(out, best_seed), out)
        _aside(out, best_seed).rmdir()
    return best_seed


def train(config: TrainConfig, resume: bool = False) -> Path:
    """Train (or continue) the run in ``config.out_dir``; returns the final model's path.

    With ``seed_retries``, a run that ends below its random dances is set aside (`set_aside`) and
    the next seed trains from scratch, up to that many times; when none gets above them, the try
    with the best round ends in ``out`` (`keep_best_try`). Ctrl-C saves a checkpoint at the step it
    stopped (then raises `KeyboardInterrupt`); ``--resume`` continues the try it stopped in."""
    out = config.out_dir
    outcome = train_run(config, resume)
    while outcome.below_chance and config.seed_retries:
        aside = set_aside(out, config.seed)
        config = dataclasses.replace(config, seed=config.seed + 1, seed_retries=config.seed_retries - 1)
        tqdm.write(f"at {outcome.steps} steps {outcome.reference.shortfall(outcome.best)}: set that run aside in {aside} "
                   f"and training again from scratch with --seed {config.seed} ({config.seed_retries} retries left after it)")
        outcome = train_run(config, reference=outcome.reference, retry=True)
    if not outcome.below_chance:
        return outcome.final
    kept, steps = keep_best_try(out, config.seed), outcome.steps
    if kept != config.seed:
        steps = json.loads((out / LOG).read_text().splitlines()[-1])["steps"]
        tqdm.write(f"no seed's run beat the random dances; seed {kept}'s, whose best round was the best, is back in "
                   f"{out} (the others are in {out / BELOW_CHANCE})")
    tqdm.write(f"warning: at {steps} steps {outcome.reference.shortfall(best_round(out))}, so {BEST_MODEL} may dance no "
               "better than chance; PPO can settle on motion that the reward model scores as it scores random "
               "motion, and a run with another --seed (or --seed-retries) is an independent try")
    return out / "model.zip"


def train_run(config: TrainConfig, resume: bool = False, reference: RandomReference | None = None,
              retry: bool = False) -> TrainOutcome:
    """Train (or continue) one run, of ``config.seed``, in ``config.out_dir``; ``reference``: random
    dances of the validation songs that an earlier try danced (they do not depend on the seed);
    ``retry``: ``out`` holds only the runs `set_aside` has just moved out of the way."""
    out = config.out_dir
    check_out_folder(out, resume or retry)
    checkpoint = latest_checkpoint(out) if resume else None
    if resume and checkpoint is None and (out / BELOW_CHANCE).is_dir():
        # A --seed-retries try stopped before its first checkpoint: the seed starts over, as it would have.
        for entry in out.iterdir():
            if entry.name not in (BELOW_CHANCE, CONFIG_FILE):
                shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
        tqdm.write(f"no checkpoint yet of the try with --seed {config.seed}: it starts from scratch")
    elif resume and checkpoint is None:
        raise TrainError(f"nothing to resume: no checkpoints in {out / 'checkpoints'}")
    torch.set_num_threads(config.torch_threads)
    # A mistyped music folder fails now, not after waiting for the services to come up.
    songs, held_out = training_songs(config), validation_songs(config)
    client, flow = connect(config)
    venv = validation = None
    try:
        model_info = client.model_info()
        problem = model_mismatch(out, model_info, f"the run in {out}") if resume else None
        if problem:
            raise TrainError(problem)
        record_model(out, model_info, config.reward_model or config.reward_url)
        library = load_library(config, client, songs)
        validation_library, library = load_validation_library(config, client, library, held_out)
        venv = make_vec_env(config, library, client, flow)
        algo = algorithm_for(config, venv.action_space)
        if checkpoint is not None:
            model = take_deferred_rewards(ALGORITHM_CLASSES[algo].load(checkpoint, env=venv, device=config.device, tensorboard_log=str(out / "tb")), venv)
            buffer = checkpoint.with_name(checkpoint.name.replace("model_", "model_replay_buffer_").replace(".zip", ".pkl"))
            if algo == "sac" and buffer.is_file():
                model.load_replay_buffer(buffer)
            tqdm.write(f"resuming {checkpoint} at step {model.num_timesteps}")
        else:
            model = make_model(config, venv, algo)
        config.save(out)
        with_buffer = algo == "sac" and config.save_replay_buffer
        checkpoints = KeepLatestReplayBuffer(
            save_freq=max(config.checkpoint_every // config.n_envs, 1),
            save_path=str(out / "checkpoints"),
            name_prefix="model",
            save_replay_buffer=with_buffer,
        )
        callbacks = [checkpoints, DanceProgress()]
        if algo == "ppo":
            callbacks.append(UpdateThreads(config.torch_threads, update_threads(config)))
        if config.validate_every and config.reward == "l1-flow":
            tqdm.write("note: no validation rounds: a w/o RM policy hears raw music features, which they do not give it")
        elif config.validate_every:
            validation = ValidationCallback(
                validation_library, validation_tracks(validation_library, config.validate_songs), client, config.env,
                config.frame_size, config.validate_every, config.validate_seconds, config.validate_penalty_limit, out,
                random_dances=RANDOM_DANCES if config.extend_to else 0, random=reference)
            callbacks.append(validation)

        def learn(steps: int) -> None:
            try:
                model.learn(total_timesteps=steps, callback=CallbackList(callbacks),
                            reset_num_timesteps=model.num_timesteps == 0 and checkpoint is None, tb_log_name=algo)
            except KeyboardInterrupt:
                saved = save_interrupted(model, out, algo, with_buffer)
                tqdm.write(f"interrupted at step {model.num_timesteps}: saved {saved}")
                raise

        if config.total_steps > model.num_timesteps:
            learn(config.total_steps - model.num_timesteps)
        # --extend-to: a whole validation round at a time (a shorter one would end before its round),
        # until the best round dances better than chance.
        while validation is not None and model.num_timesteps < config.extend_to and not validation.beats_random():
            tqdm.write(f"at {model.num_timesteps} steps {validation.random.shortfall(validation.best)}: training on "
                       f"(--extend-to {config.extend_to})")
            learn(config.validate_every)
        final = out / "model.zip"
        model.save(final)
        if validation is None:
            return TrainOutcome(final, model.num_timesteps, None, None)
        validation.prepare()  # a resumed run with nothing left to train has not read its rounds back yet
        return TrainOutcome(final, model.num_timesteps, validation.random, validation.best)
    finally:
        if validation is not None:
            validation.close()
        if venv is not None:
            venv.close()
        client.close()
        if flow is not None:
            flow.close()


def parse_bool(text: str) -> bool:
    """``1/true/yes/on`` or ``0/false/no/off`` (any case); anything else is an error, not False."""
    word = text.strip().lower()
    if word in ("1", "true", "yes", "on"):
        return True
    if word in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def parse_hyperparam(text: str) -> tuple[str, Any]:
    """``name:value`` with the value read as YAML (``ent_coef:0.01``, ``normalize_advantage:false``)."""
    name, sep, value = text.partition(":")
    if not sep or not name.strip().isidentifier():
        raise argparse.ArgumentTypeError(f"expected NAME:VALUE such as ent_coef:0.01, got {text!r}")
    try:
        return name.strip(), yaml.safe_load(value)
    except yaml.YAMLError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: the value is not valid YAML ({exc})") from None


def _flag_type(annotation: Any):
    """argparse ``type`` for a config field annotation (``list[int]`` takes ``256,256``)."""
    if typing.get_origin(annotation) is list:
        return lambda text: [int(part) for part in text.split(",") if part.strip()]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):  # ``str | None``: "none" clears it
        return lambda text: None if text.lower() == "none" else text
    return {"int": int, "float": float, "str": str}[annotation if isinstance(annotation, str) else annotation.__name__]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m clients.rl.train",
        description=__doc__.split("\n\n")[0] + " Services must be running: python -m services.reward (and services.flow with --flow-url), unless --reward-model scores here.",
        epilog="Every option can also be set in the YAML file given with --config (keys with underscores, "
        "e.g. batch_size: 256); options on the command line win. Defaults are the paper's.",
    )
    parser.add_argument("agent", nargs="?", choices=sorted(SHORT_NAMES), help="the agent to train (or use --env)")
    parser.add_argument("--config", type=Path, help="YAML file of config keys")
    parser.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --out, with the config saved there")
    hints = typing.get_type_hints(TrainConfig)
    for f in dataclasses.fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        shown = ",".join(map(str, default)) if isinstance(default, list) else default
        if hints[f.name] is bool:
            kind = dict(type=parse_bool, metavar="BOOL")
        elif typing.get_origin(hints[f.name]) is dict:
            kind = dict(type=parse_hyperparam, nargs="+", metavar="NAME:VALUE")
            shown = "none"
        else:
            kind = dict(type=_flag_type(hints[f.name]))
        # Unset by default (None) says nothing; a help that names its own default keeps it.
        said = "" if default is None or re.search(r"\bdefault[ :]", f.metadata["help"]) else f" (default: {shown})"
        # SUPPRESS: only flags actually given reach the namespace, so "--flow-url none" can clear a YAML value.
        parser.add_argument(flag, default=argparse.SUPPRESS, help=f"{f.metadata['help']}{said}", **kind)
    return parser


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """Defaults < the run's saved config (with --resume) < --config YAML < command line."""
    values: dict[str, Any] = {}
    given = vars(args)
    cli = {f.name: given[f.name] for f in dataclasses.fields(TrainConfig) if f.name in given}
    if args.agent:
        if "env" in cli:
            raise ConfigError("give the agent either as a name or with --env, not both")
        cli["env"] = args.agent
    if args.resume:
        out = Path(cli.get("out") or TrainConfig(**{k: v for k, v in cli.items() if k == "env"}).out_dir)
        saved = out / CONFIG_FILE
        if not saved.is_file():
            raise ConfigError(f"nothing to resume: {saved} does not exist")
        values.update(load_yaml(saved))
    if args.config:
        values.update(load_yaml(args.config))
    if "hyperparams" in cli:  # NAME:VALUE pairs on the command line add to (and win over) the YAML's
        cli["hyperparams"] = {**values.get("hyperparams", {}), **dict(cli["hyperparams"])}
    values.update(cli)
    if resolve_env_id(values.get("env", TrainConfig.env)) == UR5E_ID:
        values.setdefault("recovery_starts", UR5E_RECOVERY_STARTS)
    # Making the env to read its action space takes seconds for the UR5e: skip it when the run
    # already sets every key a preset could fill (a --resume reads them all from config.yaml).
    unset = any(key not in values for preset in PRESETS.values() for key in preset)
    continuous = unset and bool(has_continuous_actions(values.get("env", TrainConfig.env)))
    return TrainConfig.from_dict(resolve_preset(values, continuous, torch.cuda.is_available()))


def has_continuous_actions(env: str) -> bool | None:
    """Whether the agent ``env`` (a short name or gymnasium id) acts in a Box space; None when it
    cannot be made here (the run reports why when it makes its envs)."""
    try:
        made = gym.make(resolve_env_id(env))
    except Exception:  # noqa: BLE001 - reported, with its reason, when the run makes the env
        return None
    try:
        return isinstance(made.action_space, gym.spaces.Box)
    finally:
        made.close()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # SIGTERM (a scheduler or `kill`) stops like Ctrl-C: with a checkpoint to --resume from.
    previous = signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    config = None
    try:
        config = config_from_args(args)
        final = train(config, resume=args.resume)
    except ConfigError as exc:  # a bad flag or config key: a usage error, as argparse's own
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except (MusicLibraryError, ServiceError, TrainError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        if config is not None and latest_checkpoint(config.out_dir) is not None:
            print("interrupted; continue with --resume (the same --out)", file=sys.stderr)
        else:
            print("interrupted before training began: no checkpoint to resume from", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    print(f"wrote {final}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
