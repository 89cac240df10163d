"""Training configuration of `python -m clients.rl.train`: one dataclass, YAML in and out.

Defaults are the paper's (supplement: batch 2048, learning rate 1e-4, SAC buffer 3,000,000,
30,000 steps before learning, a gradient step per env step, episodes of at most 1,000 steps; the
rest SB3's defaults) and a policy MLP with two hidden layers and GELU. Every field is a command
line flag (``--batch-size``) and a YAML key (``batch_size``); the command line wins.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from clients.rl.envs import UR5E_ID, resolve_env_id
from dance.data.store import SPLITS
from flowdance_client.sockets import TRANSPORTS

ALGORITHMS = ("auto", "ppo", "sac")
PRESETS: dict[str, dict[str, Any]] = {
    # The paper's SAC (supplement): what the dataclass defaults are.
    "paper": dict(algo="sac", batch_size=2048, learning_rate=1e-4, sac_buffer_size=3_000_000, sac_learning_starts=30_000,
                  sac_train_freq=1, sac_gradient_steps=1, validate_every=50_000),
    # What trained a UR5e dance on 2 CPU cores fastest: PPO over 8 envs in one process (~180 env
    # steps/s with the reward model in-process), short rollouts so the policy updates every 2k steps.
    # SAC at batch 256 with one update per 4 env steps ran ~80 steps/s and at 100k steps still
    # spent a fifth of its steps below the base (see the README's results).
    "cpu": dict(algo="ppo", n_envs=8, vec_env="dummy", ppo_n_steps=256, batch_size=256, learning_rate=3e-4,
                total_steps=300_000,
                # For a run that asks for --algo sac: a buffer the run fits in (1.3 GB), not 3M (13 GB).
                sac_buffer_size=300_000, sac_learning_starts=5_000,
                # Checkpoints of one run differ by 0.07 BeatAlign on training songs: keep the best one.
                validate_every=25_000),
}
"""Training recipes for agents with continuous actions (the paper trains those with SAC), applied
to the keys a run does not set itself. Agents with discrete actions (CartPole) keep the defaults:
the paper's PPO, which trains them on a CPU. ``auto`` picks ``paper`` when CUDA is available, else
``cpu``."""
UR5E_RECOVERY_STARTS = 0.25
"""A UR5e run's default ``recovery_starts``, whatever its preset: trained from standing starts
only, one held-out dance in ten sank below the base and stayed there for half its steps."""
VEC_ENVS = ("subproc", "dummy")
REWARDS = ("rm", "l1-flow")
CONFIG_FILE = "config.yaml"


class ConfigError(ValueError):
    """A bad configuration value or file; the message names the field or file."""


def _help(text: str) -> dict[str, str]:
    return {"help": text}


@dataclass
class TrainConfig:
    """Everything one training run depends on; saved as ``config.yaml`` in its output folder."""

    env: str = field(default="cartpole", metadata=_help("agent: cartpole, ur5, or any gymnasium env id that renders rgb_array frames"))
    preset: str = field(default="auto", metadata=_help("recipe for continuous-action agents (UR5e): paper (SAC, batch 2048, lr 1e-4, buffer 3M, 30k warm-up, an update per env step, validation every 50k steps; for a GPU), cpu (PPO, 8 envs in this process, rollouts of 256 steps, batch 256, lr 3e-4, 300k steps, best_model.zip by validation every 25k steps: ~35 min for a UR5e dance on 2 cores) or auto (paper with CUDA, else cpu); flags and YAML keys given win; discrete-action agents (CartPole) keep the PPO defaults"))
    algo: str = field(default="auto", metadata=_help("ppo, sac, or auto: PPO for discrete actions, SAC for continuous ones"))
    music: str = field(default="demo-out/corpus/music", metadata=_help("folder of audio files to dance to"))
    store: str = field(default="demo-out/store", metadata=_help("extracted store whose manifest says which songs are train/test (used when it exists)"))
    music_split: str | None = field(default="train", metadata=_help("dance only to songs of this split in --store's manifest (songs it does not list are kept); 'none' for all"))
    reward: str = field(default="rm", metadata=_help("rm: the reward model's similarity; l1-flow: the w/o RM baseline, -L1 to the --store's human flow of the same music (needs --flow-url)"))
    reward_url: str = field(default="http://127.0.0.1:8000", metadata=_help("reward service URL"))
    reward_model: str | None = field(default=None, metadata=_help("exported reward model folder (flow_encoder.onnx, music_encoder.onnx): score in this process, as the service would, instead of calling --reward-url; no services needed"))
    flow_url: str | None = field(default=None, metadata=_help("flow service URL; when set, flows are computed there and sent to the reward service instead of frames"))
    stream_transport: str = field(default="auto", metadata=_help("how each step reaches the reward service (--reward-url): websocket (one connection per trainer: to its /streams/ws for the frames, or /reward/ws for the flows of --flow-url; cheaper per step than HTTP), http (a POST /streams or POST /reward per step), or auto: the WebSocket, else HTTP where the service or a proxy has none"))
    api_key: str | None = field(default=None, metadata=_help("API key of the services (default: $FLOWDANCE_API_KEY); never written to config.yaml"))
    ready_timeout: float = field(default=60.0, metadata=_help("seconds to wait for the services to be ready before giving up"))
    out: str | None = field(default=None, metadata=_help("output folder: config, checkpoints, TensorBoard logs, final model (default: runs/<env>)"))
    n_envs: int = field(default=4, metadata=_help("parallel envs"))
    vec_env: str = field(default="subproc", metadata=_help("subproc (one process per env) or dummy (all in this process)"))
    total_steps: int = field(default=1_000_000, metadata=_help("env steps to train for in total (a resumed run counts its earlier steps)"))
    seed: int = field(default=0, metadata=_help("random seed of envs and policy"))
    frame_size: int = field(default=64, metadata=_help("side in pixels of the square frames the agent is seen in"))
    max_episode_steps: int = field(default=1000, metadata=_help("longest episode"))
    checkpoint_every: int = field(default=50_000, metadata=_help("env steps between checkpoints"))
    net_arch: list[int] = field(default_factory=lambda: [256, 256], metadata=_help("hidden layer sizes of the policy and value MLPs, e.g. 256,256"))
    activation: str = field(default="gelu", metadata=_help("hidden activation: gelu, relu or tanh"))
    learning_rate: float = field(default=1e-4, metadata=_help("learning rate"))
    batch_size: int = field(default=2048, metadata=_help("minibatch size"))
    gamma: float = field(default=0.99, metadata=_help("discount factor"))
    ppo_n_steps: int = field(default=2048, metadata=_help("PPO: steps per env per rollout"))
    ppo_n_epochs: int = field(default=10, metadata=_help("PPO: epochs per rollout"))
    sac_buffer_size: int = field(default=3_000_000, metadata=_help("SAC: replay buffer size"))
    sac_learning_starts: int = field(default=30_000, metadata=_help("SAC: env steps before learning starts"))
    sac_train_freq: int = field(default=1, metadata=_help("SAC: env steps between updates"))
    sac_gradient_steps: int = field(default=1, metadata=_help("SAC: gradient steps per update"))
    validate_every: int = field(default=0, metadata=_help("env steps between validation rounds, 0 for none: the policy dances --validate-songs songs (of --validate-music, else training songs) and the best checkpoint (highest BeatAlign within --validate-penalty-limit) is kept as best_model.zip, each round logged in validation.jsonl"))
    validate_songs: int = field(default=5, metadata=_help("songs each validation round dances (spread over the songs sorted by name)"))
    validate_music: str | None = field(default=None, metadata=_help("folder of held-out songs for the validation rounds (with --validate-every), never trained on (songs also in --music are left out of training); default: --validate-songs of the training songs"))
    validate_seconds: float = field(default=20.0, metadata=_help("seconds of each validation song danced, from its start"))
    validate_penalty_limit: float = field(default=0.05, metadata=_help("largest fraction of penalised steps (UR5e: a link below the base) a best_model.zip may have"))
    extend_to: int = field(default=0, metadata=_help("with --validate-every: train past --total-steps, a validation round at a time, while no round within --validate-penalty-limit has a BeatAlign above random dances of the same songs (their mean + 2 standard deviations over 8 random dances, which cost as much as 8 rounds), while fewer than this many env steps are done (the last round may end past it); 0 stops at --total-steps whatever the rounds say"))
    seed_retries: int = field(default=0, metadata=_help("with --extend-to: when a run still dances no better than its random dances at --extend-to, set it aside in OUT/below-chance/seed-<seed>/ and train again from scratch with the next seed, up to this many times (a fresh seed is an independent try; each costs a whole run); when no try gets there, the one with the best validation round is moved back into OUT"))
    recovery_starts: float = field(default=0.0, metadata=_help(f"UR5e: fraction of training episodes that start with a link below the base, so that the policy learns to climb out of the penalty (default {UR5E_RECOVERY_STARTS} for the UR5e, 0 for other agents; validation, evaluate and dance always start standing)"))
    save_replay_buffer: bool = field(default=False, metadata=_help("SAC: save the replay buffer with the checkpoints (only the newest is kept; the whole buffer's size, 1.3 GB at 300k, 13 GB at 3M) so that --resume continues exactly; without it a resumed run refills the buffer"))
    hyperparams: dict[str, Any] = field(default_factory=dict, metadata=_help("other arguments of the SB3 algorithm, as RL Zoo takes them: --hyperparams ent_coef:0.01 gae_lambda:0.9 (values read as YAML); they win over the fields above"))
    torch_threads: int = field(default=1, metadata=_help("torch CPU threads of the learner (PPO: while it collects a rollout, beside the simulators and the reward)"))
    update_threads: int = field(default=0, metadata=_help("PPO: torch CPU threads of the update after each rollout, when nothing else runs (0: OMP_NUM_THREADS where set, as Ray sets it to a task's CPUs, else every core this process may use)"))
    reward_threads: int = field(default=1, metadata=_help("with --reward-model: threads of its ONNX runs and of the DIS flow of a step's frame pairs (with --vec-env dummy on an otherwise idle machine, its number of cores)"))
    device: str = field(default="auto", metadata=_help("torch device of the learner: auto, cpu or cuda"))
    overlap_reward: bool = field(default=True, metadata=_help("PPO: score each step's frames on a thread while the policy and the simulators make the next step (PPO needs the rewards only when a rollout ends: the same rewards, the same training, bit for bit); false waits for each step's reward. SAC always waits: it learns from each step as it comes"))

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise `ConfigError` naming the first bad field."""
        if self.preset not in ("auto", *PRESETS):
            raise ConfigError(f"preset must be one of auto, {', '.join(PRESETS)}, got {self.preset!r}")
        if self.algo not in ALGORITHMS:
            raise ConfigError(f"algo must be one of {', '.join(ALGORITHMS)}, got {self.algo!r}")
        if self.vec_env not in VEC_ENVS:
            raise ConfigError(f"vec_env must be one of {', '.join(VEC_ENVS)}, got {self.vec_env!r}")
        if self.reward not in REWARDS:
            raise ConfigError(f"reward must be one of {', '.join(REWARDS)}, got {self.reward!r}")
        if self.reward == "l1-flow" and not self.flow_url:
            raise ConfigError("reward l1-flow computes the agent's flow with the flow service: give --flow-url")
        if self.reward_model and (self.reward != "rm" or self.flow_url):
            raise ConfigError("reward_model scores the reward model here, with its own flow: it needs reward rm and no flow_url")
        if self.stream_transport not in TRANSPORTS:
            raise ConfigError(f"stream_transport must be one of {', '.join(TRANSPORTS)}, got {self.stream_transport!r}")
        if self.activation not in ("gelu", "relu", "tanh"):
            raise ConfigError(f"activation must be gelu, relu or tanh, got {self.activation!r}")
        positive = ("n_envs", "total_steps", "frame_size", "max_episode_steps", "checkpoint_every", "batch_size",
                    "ppo_n_steps", "ppo_n_epochs", "sac_buffer_size", "sac_train_freq", "sac_gradient_steps", "torch_threads", "reward_threads")
        for name in positive:
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.update_threads < 0:
            raise ConfigError(f"update_threads must be >= 0 (0: every core), got {self.update_threads}")
        if self.validate_every < 0 or self.validate_songs < 1 or not self.validate_seconds > 0:
            raise ConfigError("validate_every must be >= 0, validate_songs >= 1 and validate_seconds > 0, got "
                              f"{self.validate_every}, {self.validate_songs} and {self.validate_seconds}")
        if self.extend_to and (self.extend_to < self.total_steps or not self.validate_every):
            raise ConfigError(f"extend_to ({self.extend_to}) trains past total_steps ({self.total_steps}) by validation "
                              f"rounds: it must be 0 or >= total_steps, with validate_every > 0 (got {self.validate_every})")
        if self.seed_retries < 0 or (self.seed_retries and not self.extend_to):
            raise ConfigError(f"seed_retries ({self.seed_retries}) retries a run that ends below its random dances, "
                              "which only --extend-to dances: it must be >= 0, and 0 without extend_to")
        if not 0 <= self.validate_penalty_limit <= 1:
            raise ConfigError(f"validate_penalty_limit is a fraction of steps in [0, 1], got {self.validate_penalty_limit}")
        if not 0 <= self.recovery_starts <= 1:
            raise ConfigError(f"recovery_starts is a fraction of episodes in [0, 1], got {self.recovery_starts}")
        if self.recovery_starts and resolve_env_id(self.env) != UR5E_ID:
            raise ConfigError(f"recovery_starts puts the UR5e's links below its base; {self.env} has no such start")
        if self.frame_size < 16:
            raise ConfigError(f"frame_size must be >= 16, got {self.frame_size}")
        if not self.ready_timeout > 0:
            raise ConfigError(f"ready_timeout must be > 0, got {self.ready_timeout}")
        if self.sac_learning_starts < 0:
            raise ConfigError(f"sac_learning_starts must be >= 0, got {self.sac_learning_starts}")
        if not self.net_arch or any(size < 1 for size in self.net_arch):
            raise ConfigError(f"net_arch needs positive layer sizes, got {self.net_arch}")
        if not (self.learning_rate > 0 and 0 < self.gamma <= 1):
            raise ConfigError(f"learning_rate must be > 0 and gamma in (0, 1], got {self.learning_rate} and {self.gamma}")
        if not isinstance(self.hyperparams, dict) or not all(isinstance(k, str) and k.isidentifier() for k in self.hyperparams):
            raise ConfigError(f"hyperparams must map SB3 argument names to values, got {self.hyperparams!r}")
        if self.music_split is not None and self.music_split not in SPLITS:
            raise ConfigError(f"music_split must be one of {', '.join(SPLITS)} or none, got {self.music_split!r}")

    @property
    def out_dir(self) -> Path:
        """``out``, or ``runs/<env>`` (the env id made a folder name) when unset."""
        return Path(self.out) if self.out else Path("runs") / self.env.replace("/", "-").lower()

    def to_dict(self) -> dict[str, Any]:
        """Every field but the API key, a secret that is never written to a file."""
        return {**dataclasses.asdict(self), "api_key": None}

    def save(self, folder: str | Path) -> Path:
        """Write ``folder/config.yaml``; returns its path."""
        path = Path(folder) / CONFIG_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))
        return path

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"unknown config keys: {', '.join(unknown)}")
        try:
            return cls(**values)
        except TypeError as exc:
            raise ConfigError(str(exc)) from exc

    @classmethod
    def load(cls, path: str | Path) -> TrainConfig:
        """Read a YAML file of config keys (a subset is fine: the rest keep their defaults)."""
        return cls.from_dict(load_yaml(path))


def service_api_key(given: str | None) -> str | None:
    """The services' API key every CLI uses: ``given`` (a flag or key), else $FLOWDANCE_API_KEY."""
    return given or os.environ.get("FLOWDANCE_API_KEY")


def resolve_preset(values: dict[str, Any], continuous: bool, cuda: bool) -> dict[str, Any]:
    """``values`` (the keys a run set itself) with its preset's settings filled in where unset, for
    an agent with ``continuous`` actions, and ``preset`` resolved from ``auto`` to the one used."""
    name = values.get("preset", "auto")
    if name == "auto":
        name = "paper" if cuda else "cpu"
    if name not in PRESETS:
        raise ConfigError(f"preset must be one of auto, {', '.join(PRESETS)}, got {name!r}")
    filled = dict(values, preset=name)
    if continuous:
        for key, value in PRESETS[name].items():
            filled.setdefault(key, value)
    return filled


def load_yaml(path: str | Path) -> dict[str, Any]:
    """A YAML mapping from ``path``; `ConfigError` when it is missing or not a mapping."""
    path = Path(path)
    try:
        values = yaml.safe_load(path.read_text()) or {}
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"config {path} is not valid YAML: {exc}") from exc
    if not isinstance(values, dict):
        raise ConfigError(f"config {path} must be a mapping of keys to values")
    return values
