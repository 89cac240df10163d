import dataclasses
import json
import re
import subprocess
import time

import imageio_ffmpeg
import matplotlib.image
import numpy as np
import PIL.Image
import pytest

from clients.rl import dance, rollouts, train
from clients.rl.media import MediaError, media_streams, plot_speed, write_gif, write_video
from clients.rl.rollouts import Performance, flow_speed
from dance.music import MusicFeatures


@pytest.fixture(scope="module")
def policy(reward_url, music_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("policy")
    args = ["cartpole", "--reward-url", reward_url, "--music", str(music_dir), "--out", str(out), "--n-envs", "2",
            "--vec-env", "dummy", "--frame-size", "32", "--total-steps", "256", "--ppo-n-steps", "128",
            "--batch-size", "128", "--ppo-n-epochs", "1", "--net-arch", "16,16"]
    assert train.main(args) == 0
    return out / "model.zip"


def duration_s(path) -> float:
    report = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)], capture_output=True, text=True).stderr
    h, m, s = re.search(r"Duration: (\d+):(\d+):([\d.]+)", report).groups()
    return 3600 * int(h) + 60 * int(m) + float(s)


def test_dance_writes_a_playable_mp4_with_sound_a_plot_and_metrics(policy, reward_url, music_dir, tmp_path):
    out = tmp_path / "dance"
    song = music_dir / "mBR0.wav"
    gif = tmp_path / "dance.gif"
    assert dance.main(["--policy", str(policy), "--audio", str(song), "--out", str(out), "--reward-url", reward_url, "--video-size", "96",
                       "--gif", str(gif), "--gif-start", "1", "--gif-seconds", "2"]) == 0
    video = out / "dance.mp4"
    assert media_streams(video) == ["Video", "Audio"]
    assert duration_s(video) == pytest.approx(361 / 60, abs=0.05)  # the whole 6 s song is performed
    # Playable: decode every frame back with ffmpeg.
    reader = imageio_ffmpeg.read_frames(str(video))
    meta = next(reader)
    assert meta["size"] == (96, 96) and meta["fps"] == 60
    assert sum(1 for _ in reader) == 361
    plot = matplotlib.image.imread(out / "speed.png")
    assert plot.shape[0] > 100 and plot.shape[1] > 300
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 361 and metrics["bpm"] == 80.0 and metrics["env"] == "cartpole"
    assert set(metrics["beat"]) == {"f1_16", "f1_32", "f1_64", "align"} and set(metrics["peak"]) == set(metrics["beat"])
    assert all(0.0 <= v <= 1.0 for v in metrics["beat"].values())
    assert (out / "dance_config.yaml").is_file()
    with PIL.Image.open(gif) as image:  # 2 s at 20 FPS, looping
        assert (image.n_frames, image.size, image.info["duration"], image.info["loop"]) == (40, (96, 96), 50, 0)


def test_bad_inputs_are_reported_without_a_traceback(policy, reward_url, music_dir, tmp_path, capsys, unused_port):
    # A missing file is said at once: the service named here is down, and waiting for it (30 s)
    # would answer with the unreachable service instead of the typo.
    down = ["--reward-url", f"http://127.0.0.1:{unused_port}", "--ready-timeout", "30"]
    song = str(music_dir / "mBR0.wav")
    for args, named in ((["--policy", str(tmp_path / "none.zip"), "--audio", song], "none.zip"),
                        (["--policy", str(tmp_path / "none"), "--audio", song, "--env", "cartpole"], "none"),
                        (["--policy", str(policy), "--audio", str(tmp_path / "x.wav")], "x.wav")):
        started = time.monotonic()
        assert dance.main([*args, "--out", str(tmp_path), *down]) == 1
        err = capsys.readouterr().err
        assert f"{named}: there is no such file" in err and "Traceback" not in err
        assert time.monotonic() - started < 20
    not_audio = tmp_path / "song.wav"
    not_audio.write_text("not a wav")
    assert dance.main(["--policy", str(policy), "--audio", str(not_audio), "--out", str(tmp_path), "--reward-url", reward_url]) == 1
    err = capsys.readouterr().err
    assert "song.wav" in err and "Traceback" not in err


def test_the_reward_model_in_process_gives_the_services_dance(policy, reward_url, model_dir, music_dir, tmp_path, unused_port):
    song = music_dir / "mBR0.wav"
    common = ["--policy", str(policy), "--audio", str(song), "--video-size", "32"]
    assert dance.main([*common, "--out", str(tmp_path / "service"), "--reward-url", reward_url]) == 0
    # Nothing listens at this URL: the local run must not call it.
    local = ["--out", str(tmp_path / "local"), "--reward-model", str(model_dir), "--reward-url", f"http://127.0.0.1:{unused_port}"]
    assert dance.main([*common, *local]) == 0
    service, here = (json.loads((tmp_path / name / "metrics.json").read_text()) for name in ("service", "local"))
    assert here["beat"] == service["beat"] and here["kinematic_beats"] == service["kinematic_beats"]
    assert here["similarity_mean"] == pytest.approx(service["similarity_mean"], abs=1e-5)


def _performance(speeds, beats, audio, bpm=120.0):
    n = len(speeds)
    music = MusicFeatures(np.zeros((n, 35), np.float32), np.asarray(beats, np.int64), np.asarray(beats, np.int64), bpm, 60.0, "test")
    return Performance(np.zeros((n, 16, 16, 3), np.uint8), np.asarray(speeds, float), "test", music, np.zeros(n - 1), [], audio)


def test_scores_see_kinematic_beats_on_the_music_beats(music_dir):
    # Speed |sin|: minima every 30 frames (at 0, 30, 60, ...); 120 BPM beats fall every 30 frames.
    t = np.arange(300)
    speeds = np.abs(np.sin(np.pi * t / 30)) + 0.1
    on_beat = _performance(speeds, np.arange(30, 300, 30), music_dir / "mBR0.wav").scores()
    assert on_beat["kinematic_beats"] == 9  # 30..270; the curve's ends are never beats
    assert on_beat["beat"]["align"] == pytest.approx(1.0) and on_beat["beat"]["f1_64"] == pytest.approx(1.0)
    # Beats shifted by half a beat period (15 frames): d = 15, exp(-15² / 18) ≈ 0.
    off_beat = _performance(speeds, np.arange(15, 300, 30), music_dir / "mBR0.wav").scores()
    assert off_beat["beat"]["align"] < 1e-5 and off_beat["beat"]["f1_16"] == 0.0


def test_flow_speed_grows_with_motion():
    def moving_square(step):
        frames = np.zeros((6, 48, 48, 3), np.uint8)
        for i in range(6):
            frames[i, 16:32, 8 + i * step : 24 + i * step] = 255
        return frames

    still, slow, fast = (flow_speed(moving_square(step)) for step in (0, 1, 3))
    assert still.shape == (6,) and np.allclose(still, 0, atol=1e-3)
    assert slow[1:].mean() > 0.02 and fast[1:].mean() > 2 * slow[1:].mean()


def test_video_and_plot_writers_on_a_known_performance(music_dir, tmp_path):
    speeds = np.abs(np.sin(np.pi * np.arange(120) / 30))
    performance = _performance(speeds, [30, 60, 90], music_dir / "mPO1.wav")
    performance.frames[:, 4:12, 4:12] = 200
    video = write_video(performance, tmp_path / "v.mp4")
    assert media_streams(video) == ["Video", "Audio"]
    assert duration_s(video) == pytest.approx(2.0, abs=0.1)  # the 6 s song is cut to the 2 s of video
    first = next(f for i, f in enumerate(imageio_ffmpeg.read_frames(str(video))) if i == 1)
    decoded = np.frombuffer(first, np.uint8).reshape(16, 16, 3)
    assert abs(int(decoded[8, 8, 0]) - 200) < 20 and decoded[0, 0, 0] < 20
    assert plot_speed(performance, tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    performance.frames[:, :, :, 1] = np.arange(120, dtype=np.uint8)[:, None, None]  # each frame's index in green
    with PIL.Image.open(write_gif(performance, tmp_path / "g.gif", start=0.5, seconds=1.0)) as image:
        assert image.n_frames == 20  # every third frame of 0.5-1.5 s
        image.seek(1)
        rgb = np.asarray(image.convert("RGB"))
    assert abs(int(rgb[0, 0, 1]) - 33) <= 2 and abs(int(rgb[8, 8, 0]) - 200) <= 8  # frame 30 + 3, the square kept
    with pytest.raises(MediaError, match="starts at 5 s"):
        write_gif(performance, tmp_path / "late.gif", start=5.0)


@pytest.mark.parametrize(("height", "width"), [(17, 33), (33, 16)])
def test_a_video_of_odd_sides_is_padded_to_even_ones_that_h264_takes(music_dir, tmp_path, height, width):
    # yuv420p H.264 needs even sides: ffmpeg used to refuse odd ones (a broken pipe, or an mp4
    # with no stream at all), so --video-size 33 gave a traceback or an empty file.
    performance = _performance(np.zeros(60), [30], music_dir / "mPO1.wav")
    frames = np.zeros((60, height, width, 3), np.uint8)
    frames[:, :, -1] = 220  # the last column bright: the padding repeats it
    video = write_video(dataclasses.replace(performance, frames=frames), tmp_path / "odd.mp4")
    assert media_streams(video) == ["Video", "Audio"]
    reader = imageio_ffmpeg.read_frames(str(video))
    even = (height + height % 2, width + width % 2)
    assert next(reader)["size"] == (even[1], even[0])
    decoded = [np.frombuffer(f, np.uint8).reshape(*even, 3) for f in reader]
    assert len(decoded) == 60
    assert decoded[10][:, -1].mean() > 180 and decoded[10][:, 1:width // 2].mean() < 30


def test_penalised_steps_are_the_steps_the_env_punished(reward_client, music_dir):
    class PushRight:
        """Always pushes the cart right: it leaves the view (-1, episode over) again and again."""

        def predict(self, observation, deterministic=True):
            return np.ones(len(observation), dtype=np.int64), None

    performance = rollouts.perform(PushRight(), "cartpole", music_dir / "mBR0.wav", client=reward_client,
                                frame_size=32, video_size=32, progress=False)
    scores = performance.scores()
    # From rest, 1 s of pushing takes the cart 2.4 m to the edge: several restarts in the song.
    assert len(performance.restarts) >= 2
    # Every restart followed a step that left the view; the song's last step may leave it too.
    assert len(performance.restarts) <= scores["penalised_steps"] <= len(performance.restarts) + 1
    assert scores["penalised_fraction"] == pytest.approx(scores["penalised_steps"] / (len(performance.frames) - 1))


def test_photoreal_is_for_the_ur5e_only(policy, reward_url, music_dir, tmp_path, capsys):
    assert dance.main(["--policy", str(policy), "--audio", str(music_dir / "mBR0.wav"), "--out", str(tmp_path),
                       "--reward-url", reward_url, "--photoreal"]) == 1
    assert "--photoreal renders the UR5e's meshes" in capsys.readouterr().err


PHOTOREAL_CHECK = """
import sys
import numpy as np
from clients.rl import rollouts
from clients.rl.envs.ur5e import DancingUR5eEnv
from clients.rl.local_reward import LocalRewardModel

class HoldStill:
    def predict(self, observation, deterministic=True):
        return np.zeros((len(observation), 7), dtype=np.float32), None

with LocalRewardModel(sys.argv[1]) as model:
    performance = rollouts.perform(HoldStill(), "ur5", sys.argv[2], client=model, frame_size=32, video_size=32,
                                progress=False, env_options={"renderer": "mujoco"})
photoreal, drawn = DancingUR5eEnv(frame_size=32, renderer="mujoco"), DancingUR5eEnv(frame_size=32)
expected, silhouettes = photoreal.reset(seed=0)[1]["frame"], drawn.reset(seed=0)[1]["frame"]
first = performance.frames[0].astype(int)
print(np.abs(first - expected).mean(), np.abs(first - silhouettes).mean())
"""


@pytest.mark.robosuite
def test_a_photoreal_ur5e_dance_is_filmed_with_mujoco(model_dir, music_dir):
    # In its own process: MuJoCo's EGL display is process-wide, and the renderers this test makes and
    # closes left it unusable for later tests in the same process (EGL_NOT_INITIALIZED).
    import os
    import sys

    result = subprocess.run([sys.executable, "-c", PHOTOREAL_CHECK, str(model_dir), str(music_dir / "mBR0.wav")],
                            capture_output=True, text=True, timeout=300, env={**os.environ, "MUJOCO_GL": "egl"})
    assert result.returncode == 0, result.stderr[-2000:]
    to_photoreal, to_drawn = (float(v) for v in result.stdout.split()[-2:])
    # The first frame is MuJoCo's render of the reset pose, not the drawn silhouettes.
    assert to_photoreal < 2 < to_drawn


def test_a_policy_away_from_its_run_folder_loads_with_its_own_algorithm(tmp_path):
    # Continuous actions without a config.yaml used to be taken for SAC; the zip names its policy class.
    from stable_baselines3 import PPO, SAC

    ppo, sac = tmp_path / "ppo.zip", tmp_path / "sac.zip"
    PPO("MlpPolicy", "Pendulum-v1", n_steps=16, batch_size=16, device="cpu").save(ppo)
    SAC("MlpPolicy", "Pendulum-v1", buffer_size=100, device="cpu").save(sac)
    assert type(rollouts.load_policy(ppo, "Pendulum-v1", None)) is PPO
    assert type(rollouts.load_policy(sac, "Pendulum-v1", None)) is SAC


def test_the_dance_goes_beside_its_run_and_the_api_key_into_no_file(policy, model_dir, music_dir, tmp_path, monkeypatch):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    for name in ("config.yaml", "model.zip"):
        (run / name).write_bytes((policy.parent / name).read_bytes())
    checkpoint = run / "checkpoints" / "model_256_steps.zip"
    checkpoint.write_bytes(policy.read_bytes())
    monkeypatch.setenv("FLOWDANCE_API_KEY", "key-from-the-environment")
    song = music_dir / "mBR0.wav"
    # A checkpoint's dance lands in its run folder, one folder per song, not in a shared default.
    assert dance.main(["--policy", str(checkpoint), "--audio", str(song), "--reward-model", str(model_dir), "--video-size", "32",
                       "--api-key", "key-on-the-command-line"]) == 0
    out = run / "dance" / "mBR0"
    assert (out / "dance.mp4").is_file() and (out / "metrics.json").is_file()
    for path in out.iterdir():
        assert b"key-on-the-command-line" not in path.read_bytes() and b"key-from-the-environment" not in path.read_bytes()


def test_a_training_run_writes_no_api_key(model_dir, music_dir, tmp_path):
    out = tmp_path / "run"
    args = ["cartpole", "--reward-model", str(model_dir), "--music", str(music_dir), "--out", str(out), "--api-key", "s3cret-key",
            "--n-envs", "1", "--vec-env", "dummy", "--frame-size", "32", "--total-steps", "64", "--ppo-n-steps", "64",
            "--batch-size", "64", "--ppo-n-epochs", "1", "--net-arch", "8,8"]
    assert train.main(args) == 0
    assert not [p for p in out.rglob("*") if p.is_file() and b"s3cret-key" in p.read_bytes()]


def test_the_video_marks_music_beats_kinematic_beats_and_the_similarity(music_dir, tmp_path):
    from clients.rl.media import KINEMATIC_BEAT_COLOUR, MUSIC_BEAT_COLOUR, SIMILARITY_COLOUR, marked

    # Kinematic beats (speed minima) at 15, 45 and 75; music beats at 30 and 60.
    speeds = np.abs(np.sin(np.pi * (np.arange(80) - 15) / 30)) + 0.1
    performance = _performance(speeds, [30, 60], music_dir / "mPO1.wav")
    performance = dataclasses.replace(performance, frames=np.zeros((80, 40, 40, 3), np.uint8), similarity=np.linspace(-1, 1, 79))
    frames = marked(performance).frames
    side = 4  # 40 px // 10
    music_corner, kinematic_corner = (slice(0, side), slice(40 - side, 40)), (slice(0, side), slice(40 - 2 * side - 1, 40 - side - 1))
    for t in range(80):
        on_music = any(b <= t < b + 6 for b in (30, 60))
        on_kinematic = any(b <= t < b + 6 for b in (15, 45, 75))
        assert (frames[t][music_corner] == MUSIC_BEAT_COLOUR).all() == on_music, t
        assert (frames[t][kinematic_corner] == KINEMATIC_BEAT_COLOUR).all() == on_kinematic, t
    # Frame t shows the pair (t-1, t): similarity[t-1] = -1 + 2 (t-1) / 78 -> (s + 1) / 2 of 40 px.
    for t in (1, 40, 79):
        s = -1 + 2 * (t - 1) / 78
        expected = round((s + 1) / 2 * 40)
        row = frames[t, -1]
        assert (row[:expected] == SIMILARITY_COLOUR).all() and (row[expected:] == 0).all(), t
    assert (frames[0, -1] == 0).all()  # no pair before the first frame
    assert (performance.frames == 0).all()  # the performance itself is untouched


def test_the_speed_plot_draws_the_similarity(music_dir, tmp_path):
    speeds = np.abs(np.sin(np.pi * np.arange(120) / 30))
    low = _performance(speeds, [30, 60, 90], music_dir / "mPO1.wav")
    high = dataclasses.replace(low, similarity=np.full(119, 0.8))
    a = matplotlib.image.imread(plot_speed(dataclasses.replace(low, similarity=np.full(119, -0.8)), tmp_path / "low.png"))
    b = matplotlib.image.imread(plot_speed(high, tmp_path / "high.png"))
    # Same speeds and beats: only the similarity trace (green, top against bottom) differs.
    green = lambda image: (image[..., 1] > image[..., 0] + 0.2) & (image[..., 1] > image[..., 2] + 0.2)  # noqa: E731
    rows_a, rows_b = np.flatnonzero(green(a).any(axis=1)), np.flatnonzero(green(b).any(axis=1))
    # Beyond the legend's swatch (the same row in both), the trace: high up for 0.8, low for -0.8.
    assert len(rows_a) > 1 and len(rows_b) > 1 and rows_b.min() < rows_a.min() and rows_b.max() < rows_a.max()
