import dataclasses
import html
import json
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from clients.rl import evaluate as evaluate_module
from clients.rl import train
from clients.rl.envs import make_dance_env
from clients.rl.evaluate import EvaluateConfig, evaluate, main, parse_policies
from clients.rl.l1_flow_reward import make_l1_flow_wrapper
from clients.rl.media import media_streams
from clients.rl.music_library import MusicLibrary, audio_files
from dance.metrics import beat_align_score
from dance.music import music_features
from flowdance_client import FlowClient, RewardClient

SECONDS = 3.0
SEEDS = [0, 1]
VIDEO = 32


def beat_dancer(beats, frames):
    """(frames, 2, 2) joints that stop exactly on each beat: between beats b_k and b_k+1 a joint
    travels x = k + u - sin(2 pi u) / (2 pi), u the fraction of the beat gone, whose speed
    1 - cos(2 pi u) is 0 on the beats and largest half-way."""
    t = np.arange(frames, dtype=np.float64)
    edges = np.concatenate([[0], beats, [frames]])
    x = np.zeros(frames)
    for k in range(len(edges) - 1):
        start, end = edges[k], edges[k + 1]
        inside = (t >= start) & (t < end)
        u = (t[inside] - start) / max(end - start, 1)
        x[inside] = k + u - np.sin(2 * np.pi * u) / (2 * np.pi)
    joints = np.zeros((frames, 2, 2), dtype=np.float32)
    joints[:, 0, 0] = 10 * x
    joints[:, 1, 1] = 5 * x
    return joints


@pytest.fixture(scope="module")
def store(music_dir, tmp_path_factory):
    """A store (internals.md layout) holding both songs as test music, each with one dancer on its beats."""
    root = tmp_path_factory.mktemp("store")
    videos, music = [], {}
    for path in sorted(music_dir.glob("*.wav")):
        features = music_features(path)
        features.save(root / "music" / f"{path.stem}.npz")
        frames = len(features.features)
        video_id = f"g{path.stem[1:3]}_sBM_c01_d01_{path.stem}_ch01"
        (root / "joints").mkdir(exist_ok=True)
        np.save(root / "joints" / f"{video_id}.npy", beat_dancer(features.beats, frames))
        (root / "flows").mkdir(exist_ok=True)
        np.save(root / "flows" / f"{video_id}.npy", np.zeros((frames, 2, 32, 32), dtype=np.float16))  # a dancer seen standing still
        videos.append({"video_id": video_id, "music_id": path.stem, "split": "test", "frames": frames, "height": 32, "width": 32,
                       "flow": f"flows/{video_id}.npy", "joints": f"joints/{video_id}.npy"})
        music[path.stem] = {"path": f"music/{path.stem}.npz", "split": "test", "frames": frames, "bpm": features.bpm}
    manifest = {"feature_version": "aist35-v1", "backend": "dis", "fps": 60, "short_side": 32, "source": str(music_dir.parent),
                "videos": videos, "music": music, "skipped": [], "backend_options": {}}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


@pytest.fixture(scope="module")
def policy(reward_url, music_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("policy")
    args = ["cartpole", "--reward-url", reward_url, "--music", str(music_dir), "--music-split", "none", "--out", str(out),
            "--n-envs", "2", "--vec-env", "dummy", "--frame-size", "32", "--total-steps", "256", "--ppo-n-steps", "128",
            "--batch-size", "128", "--ppo-n-epochs", "1", "--net-arch", "16,16"]
    assert train.main(args) == 0
    return out / "model.zip"


@pytest.fixture(scope="module")
def no_rm_policy(store, music_dir, reward_url, flow_url, tmp_path_factory):
    """An untrained w/o RM policy: PPO on the L1-flow env, observing [m_t ; s_t]."""
    with RewardClient(reward_url) as client:
        library = MusicLibrary.register(client, audio_files(music_dir), progress=False)
    venv = DummyVecEnv([lambda: make_dance_env("cartpole", tracks=library.episodes(), frame_size=32)])
    with FlowClient(flow_url) as flow_client:
        model = PPO("MlpPolicy", make_l1_flow_wrapper(venv, flow_client, store, library), n_steps=16, batch_size=16, device="cpu", seed=0)
    path = tmp_path_factory.mktemp("no-rm") / "model.zip"
    model.save(path)
    return path


@pytest.fixture(scope="module")
def evaluated(policy, no_rm_policy, store, music_dir, reward_url, flow_url, tmp_path_factory):
    broken = tmp_path_factory.mktemp("broken") / "model.zip"
    broken.write_bytes(b"not a zip file")
    config = EvaluateConfig(
        agent="cartpole", policies=[f"rm={policy}", f"no-rm={no_rm_policy}", f"broken={broken}"], data=str(store), music=str(music_dir),
        reward_url=reward_url, flow_url=flow_url, seeds=SEEDS, max_seconds=SECONDS, frame_size=32, video_size=VIDEO,
        out=str(tmp_path_factory.mktemp("evaluate")),
    )
    return config, evaluate(config, progress=False)


def rows_by_label(table):
    return {row["label"]: row for row in table["rows"]}


def test_the_table_has_every_row(evaluated):
    config, table = evaluated
    assert table["songs"] == ["mBR0", "mPO1"]
    labels = [row["label"] for row in table["rows"]]
    assert labels == [
        "paper: AIST++ dancers", "paper: Proposed w/o RM", "paper: Proposed w/ RM",
        "Dataset dancers (joints)", "Dataset dancers vs other song",
        "Proposed w/ RM", "Proposed w/ RM vs other song",
        "Proposed w/o RM", "Proposed w/o RM vs other song",
        "BPM-based control", "BPM-based control vs other song",
        "Random policy", "Random policy vs other song",
        "broken", "broken vs other song",
    ]
    rows = rows_by_label(table)
    for label in ("Proposed w/ RM", "Proposed w/ RM vs other song", "Proposed w/o RM", "Random policy", "Random policy vs other song"):
        assert rows[label]["status"] == "ok" and rows[label]["n"] == 2 * len(SEEDS)
        for kind in ("beat", "peak"):
            for key in ("f1_16", "f1_32", "f1_64", "align"):
                assert 0.0 <= rows[label]["scores"][kind][key]["mean"] <= 1.0
    # The paper's Table 1 numbers (PAPER_TABLE).
    assert [rows["paper: Proposed w/ RM"]["scores"]["beat"][k]["mean"] for k in ("f1_16", "f1_32", "f1_64", "align")] == [0.395, 0.209, 0.100, 0.206]
    assert rows["paper: AIST++ dancers"]["scores"]["beat"]["align"]["mean"] == 0.259
    # CartPole's BPM control is reported only if it stays in view (the paper: it does not).
    bpm = rows["BPM-based control"]
    assert bpm["status"] in ("ok", "n/a")
    if bpm["status"] == "n/a":
        assert "camera view" in bpm["note"] and bpm["scores"] is None
    markdown = (config.out_dir / "table.md").read_text()
    for label in labels:
        assert f"**{label}**" in markdown
    assert "±" in markdown and json.loads((config.out_dir / "table.json").read_text()) == table
    page = (config.out_dir / "index.html").read_text()  # played in a browser by test_index_html_...
    for label in labels:
        assert f"<th rowspan=\"2\">{html.escape(label)}</th>" in page


def test_the_random_policy_dances_each_song_its_own_way(evaluated):
    # One dance for every song would make its other-song control that same dance scored again.
    config, _ = evaluated
    records = [json.loads(p.read_text()) for p in sorted((config.out_dir / "results" / "random").glob("*_seed0.json"))]
    assert [r["song"] for r in records] == ["mBR0", "mPO1"]
    assert records[0]["kinematic_beat_frames"] != records[1]["kinematic_beat_frames"]


def test_a_policy_that_fails_to_load_is_a_row_not_a_crash(evaluated):
    _, table = evaluated
    row = rows_by_label(table)["broken"]
    assert row["status"] == "failed" and row["scores"] is None
    assert "broken" in row["note"] and "model.zip" in row["note"]


def test_dataset_dancers_on_their_beats_align_perfectly_and_less_with_another_song(evaluated):
    _, table = evaluated
    rows = rows_by_label(table)
    own, other = rows["Dataset dancers (joints)"], rows["Dataset dancers vs other song"]
    assert own["n"] == 2 and own["scores"]["beat"]["align"]["mean"] == pytest.approx(1.0)  # every stop is on a beat
    assert own["scores"]["beat"]["align"]["se"] == pytest.approx(0.0)
    assert other["scores"]["beat"]["align"]["mean"] < 0.8  # 80 and 90 BPM beats drift apart


def test_means_and_errors_are_over_the_cached_songs_and_seeds(evaluated):
    config, table = evaluated
    results = sorted((config.out_dir / "results").glob("random/*.json"))
    assert [p.name for p in results] == ["mBR0_seed0.json", "mBR0_seed1.json", "mPO1_seed0.json", "mPO1_seed1.json"]
    records = [json.loads(p.read_text()) for p in results]
    align = np.array([r["beat"]["align"] for r in records])
    row = rows_by_label(table)["Random policy"]
    assert row["scores"]["beat"]["align"]["mean"] == pytest.approx(align.mean())
    assert row["scores"]["beat"]["align"]["se"] == pytest.approx(align.std(ddof=1) / 2)
    # The control scores each dance's kinematic beats against the other song's beats (cut alike).
    songs = {p.stem: music_features(p) for p in (config.out_dir / "songs").glob("*.wav")}
    controls = []
    for r in records:
        other = songs["mPO1" if r["song"] == "mBR0" else "mBR0"]
        frames = min(r["frames"], len(other.features))
        beats = np.array(r["kinematic_beat_frames"])
        controls.append(beat_align_score(beats[beats < frames], other.beats[other.beats < frames]))
    assert rows_by_label(table)["Random policy vs other song"]["scores"]["beat"]["align"]["mean"] == pytest.approx(np.mean(controls))
    # The 3 s cut: 92160 samples at 30720 Hz, hop 512: 92160 // 512 + 1 = 181 frames, all danced.
    assert [r["frames"] for r in records] == [181] * 4


def test_l1_distance_to_the_human_flow_is_reported_with_a_flow_service(evaluated):
    config, table = evaluated
    records = [json.loads(p.read_text()) for p in (config.out_dir / "results").glob("*/*.json")]
    assert len(records) == 4 * 2 * len(SEEDS)
    # Against a still human (zero flow) the distance is the dance's own mean flow: positive for
    # a random CartPole, which never stands still for 3 s.
    assert all(r["l1_to_human"] > 0 for r in records if r["method"] == "random")
    row = rows_by_label(table)["Random policy"]
    assert row["l1_to_human_mean"] == pytest.approx(np.mean([r["l1_to_human"] for r in records if r["method"] == "random"]))
    assert "L1 to human flow" in row["note"]


def test_side_by_side_videos_have_each_dancing_method_and_the_music(evaluated):
    config, table = evaluated
    assert sorted(table["videos"]) == sorted(str(config.out_dir / "videos" / f"{s}.mp4") for s in ("mBR0", "mPO1"))
    import imageio_ffmpeg

    for video in table["videos"]:
        assert media_streams(video) == ["Video", "Audio"]
        reader = imageio_ffmpeg.read_frames(video)
        meta = next(reader)
        assert tuple(meta["size"]) == (4 * VIDEO, VIDEO)  # w/ RM, w/o RM, BPM and random side by side (not the broken one)
        reader.close()


VIDEO_STATES = """[...document.querySelectorAll('video')].map(v => ({
    src: v.getAttribute('src'), readyState: v.readyState, width: v.videoWidth, height: v.videoHeight,
    error: v.error && v.error.code, duration: v.duration}))"""


def test_index_html_shows_the_table_and_plays_every_video_in_a_browser(evaluated, chromium, serve_folder, tmp_path):
    config, table = evaluated
    url = serve_folder(config.out_dir)
    page = chromium.new_page(viewport={"width": 1000, "height": 700})
    requests, problems = [], []
    page.on("request", lambda request: requests.append(request.url))
    page.on("pageerror", lambda error: problems.append(f"page error: {error}"))
    page.on("response", lambda response: response.status >= 400 and problems.append(f"{response.status} {response.url}"))
    try:
        page.goto(f"{url}/index.html")
        # Each row is a <tbody> whose Beat line starts with the row's label, as in table.md.
        assert page.locator("tbody th").all_inner_texts() == [r["label"] for r in table["rows"]]
        assert page.locator("tbody tr").count() == 2 * len(table["rows"])
        assert page.locator("tbody[data-status=failed] th").all_inner_texts() == ["broken", "broken vs other song"]
        # readyState 2 (HAVE_CURRENT_DATA): the browser has decoded a frame of the H.264 video.
        page.wait_for_function("[...document.querySelectorAll('video')].every(v => v.readyState >= 2 || v.error)", timeout=30_000)
        videos = page.evaluate(VIDEO_STATES)
        assert [v["src"] for v in videos] == ["videos/mBR0.mp4", "videos/mPO1.mp4"]  # relative: the folder can move
        for video in videos:
            assert video["error"] is None and video["readyState"] >= 2, video
            assert (video["width"], video["height"]) == (4 * VIDEO, VIDEO) and video["duration"] == pytest.approx(SECONDS, abs=0.1)
        captions = page.locator("figcaption").all_inner_texts()
        assert all("Proposed w/ RM" in c and c.endswith("Random policy") for c in captions), captions
        # Seek into the dance, so a danced frame with its marks is on screen rather than the first.
        page.evaluate("Promise.all([...document.querySelectorAll('video')].map(v => new Promise(done => {"
                      " v.addEventListener('seeked', done, {once: true}); v.currentTime = 1.0; })))")
        shot = tmp_path / "index.png"
        page.screenshot(path=str(shot), full_page=True)
        video_shot = tmp_path / "video.png"
        page.locator("video").first.screenshot(path=str(video_shot))
    finally:
        page.close()
    assert not problems, problems
    assert all(r.startswith(url) for r in requests), [r for r in requests if not r.startswith(url)]  # no outside assets
    import cv2

    image = cv2.imread(str(shot))
    assert image.shape[1] == 1000 and image.shape[0] > 700  # the whole page: table and videos below the fold
    assert image.std() > 20 and len(np.unique(image.reshape(-1, 3), axis=0)) > 50, "the screenshot is blank"
    frame = cv2.imread(str(video_shot))
    # The video's own pixels, not the even black box of a video that did not paint: CartPole's light cart and pole.
    assert frame.std() > 10 and (frame > 200).all(axis=2).any(), (frame.mean(), frame.std())


def test_a_rerun_reuses_the_cached_dances(evaluated, monkeypatch):
    config, table = evaluated

    def must_not_perform(*args, **kwargs):
        raise AssertionError("a cached (method, song, seed) was performed again")

    monkeypatch.setattr(evaluate_module, "perform", must_not_perform)
    rerun = evaluate(config, progress=False)
    assert rerun["rows"] == table["rows"]


def test_cli_help_errors_and_settings_mismatch(evaluated, capsys, unused_port):
    config, _ = evaluated
    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--agent", "--policy", "--data", "--music", "--reward-url", "--seeds", "--max-seconds", "--out", "--videos", "--no-videos"):
        assert flag in text
    assert main(["--policy", "no-equals-sign", "--out", str(config.out_dir.parent / "bad")]) == 2
    assert "METHOD=CKPT" in capsys.readouterr().err
    songs = ["--music", config.music, "--data", config.data]
    assert main(["--reward-url", f"http://127.0.0.1:{unused_port}", "--ready-timeout", "0.3", *songs, "--out", str(config.out_dir.parent / "down")]) == 1
    err = capsys.readouterr().err
    assert "reward service" in err and "Traceback" not in err
    # Mistyped paths are said at once, before waiting 30 s for a service that is down.
    down = ["--reward-url", f"http://127.0.0.1:{unused_port}", "--ready-timeout", "30", "--out", str(config.out_dir.parent / "typo")]
    missing = config.out_dir.parent / "no-such-run" / "model.zip"
    assert main([*down, *songs, "--policy", f"rm={missing}"]) == 2
    assert f"there is no file {missing}" in capsys.readouterr().err
    assert main([*down, "--music", str(config.out_dir.parent / "no-such-songs"), "--data", config.data]) == 1
    err = capsys.readouterr().err
    assert "no-such-songs does not exist" in err and "unreachable" not in err
    assert main(["--max-seconds", "2", "--out", str(config.out_dir), "--reward-url", config.reward_url, "--music", config.music, "--data", config.data]) == 1
    assert "max_seconds" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.robosuite
def test_ur5_table_reports_the_bpm_control_scored_on_joint_velocities(store, music_dir, reward_url, tmp_path):
    config = EvaluateConfig(agent="ur5", data=str(store), music=str(music_dir), reward_url=reward_url, seeds=[0],
                            max_seconds=4.0, frame_size=32, video_size=32, out=str(tmp_path), videos=False)
    table = evaluate(config, progress=False)
    rows = rows_by_label(table)
    assert [label for label in rows if label.startswith("paper:")] == [
        "paper: AIST++ dancers", "paper: BPM-based control", "paper: Proposed w/o RM", "paper: Proposed w/ RM"]
    assert rows["BPM-based control"]["status"] == "ok" and rows["BPM-based control"]["n"] == 2
    records = [json.loads(p.read_text()) for p in (tmp_path / "results" / "bpm").glob("*.json")]
    assert {r["speed_source"] for r in records} == {"env kinematics"}  # the UR5e's joint-velocity norm
    assert all(r["kinematic_beats"] > 0 for r in records)
    # Its speed dips where the command changes, on its own song's beats: another song's fit worse.
    own, other = rows["BPM-based control"], rows["BPM-based control vs other song"]
    assert own["scores"]["beat"]["align"]["mean"] > other["scores"]["beat"]["align"]["mean"]
    # Each dance counts the steps the env penalised (a link below the base), as a share of its steps.
    for r in records:
        assert 0 <= r["penalised_steps"] <= r["frames"] - 1
        assert r["penalised_fraction"] == pytest.approx(r["penalised_steps"] / (r["frames"] - 1))
    assert 0.0 <= own["penalised_fraction"] <= 1.0 and "% of steps" in own["note"]


def test_a_policy_named_without_zip_is_the_zip_sb3_loads(tmp_path):
    (tmp_path / "model.zip").write_bytes(b"zip")
    (method,) = parse_policies([f"rm={tmp_path / 'model'}"])
    # load_policy opens exactly this path: "model" itself is no file.
    assert (method.name, method.checkpoint) == ("rm", tmp_path / "model.zip")


def test_a_checkpoint_trained_further_at_the_same_path_is_danced_again(tmp_path):
    from clients.rl.evaluate import Method

    checkpoint = tmp_path / "model.zip"
    checkpoint.write_bytes(b"weights after 300k steps")
    before = Method("rm", checkpoint).tag
    assert Method("rm", checkpoint).tag == before  # unchanged file: its cached dances are reused
    checkpoint.write_bytes(b"weights after 450k steps")
    assert Method("rm", checkpoint).tag != before
    assert Method("rm", checkpoint).tag.startswith("rm-model-")


def test_reference_beats_beside_a_song_replace_the_tracked_ones(evaluated, tmp_path):
    config, table = evaluated
    songs = tmp_path / "songs"
    songs.mkdir()
    for wav in sorted(Path(config.music).glob("*.wav")):
        (songs / wav.name).write_bytes(wav.read_bytes())
        record = json.loads((config.out_dir / "results" / "random" / f"{wav.stem}_seed0.json").read_text())
        # Reference beats exactly where the random dance's own kinematic beats fell: it must score perfectly.
        (songs / f"{wav.stem}.beats").write_text("# beat times in seconds\n" + "".join(f"{f / 60:.6f}\n" for f in record["kinematic_beat_frames"]))
    rerun = evaluate(dataclasses.replace(config, music=str(songs), seeds=[0], videos=False), progress=False)
    assert set(rerun["beats"].values()) == {"reference"}
    assert set(table["beats"].values()) == {"tracked"}
    beat = rows_by_label(rerun)["Random policy"]["scores"]["beat"]
    assert beat["f1_16"]["mean"] == pytest.approx(1.0) and beat["align"]["mean"] == pytest.approx(1.0)
    assert rows_by_label(table)["Random policy"]["scores"]["beat"]["f1_16"]["mean"] < 1.0


def test_reference_beats_become_frames_inside_the_song(tmp_path):
    music = music_features(np.sin(np.linspace(0, 2000, 30720 * 2)).astype(np.float32) * 0.5, sr=30720)
    path = tmp_path / "song.beats"
    path.write_text("0.5 1\n1.0 2\n1.0 2\n1.51\n99.0\n")
    # 0.5 s -> frame 30, 1.0 -> 60 (once), 1.51 -> 90.6 -> 91, 99 s lies past the song's end.
    assert evaluate_module.with_reference_beats(music, path).beats.tolist() == [30, 60, 91]
    path.write_text("half past one\n")
    with pytest.raises(evaluate_module.EvaluateError, match="song.beats:1"):
        evaluate_module.with_reference_beats(music, path)
