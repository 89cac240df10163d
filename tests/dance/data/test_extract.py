import json
import shutil
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from dance.data import synth_dancer
from dance.data.extract import main, read_frames, resize_flow, stored_size
from dance.data.store import Store, StoreError
from dance.data.synth_music import synth_track
from dance.metrics import beat_align_score, kinematic_beats
from dance.music import FEATURE_VERSION

# Limb segments of the 15-joint figure, for masks drawn from the stored joints.
BONES = [(0, 1), (1, 2), (1, 3), (3, 4), (4, 5), (1, 6), (6, 7), (7, 8), (2, 9), (9, 10), (10, 11), (2, 12), (12, 13), (13, 14)]


def test_store_round_trip(tiny_corpus, tiny_store):
    store = Store(tiny_store)
    m = store.manifest
    assert (m["feature_version"], m["backend"], m["fps"], m["short_side"]) == (FEATURE_VERSION, "dis", 60, 48)
    assert m["skipped"] == []
    assert sorted(v["video_id"] for v in store.videos()) == sorted(p.stem for p in (tiny_corpus / "videos").glob("*.mp4"))
    for v in store.videos():
        flow = store.flows(v["video_id"])
        assert flow.dtype == np.float16 and flow.shape == (360, 2, 48, 48) == (v["frames"], 2, v["height"], v["width"])
        assert not flow[0].any() and np.abs(flow[1:]).max() > 0.1
        assert store.joints(v["video_id"]).shape == (360, 15, 2)
        music = store.music(v["music_id"])
        assert music.features.shape == (361, 35)  # 6 s at 30720 Hz: 184320 // 512 + 1
        assert m["music"][v["music_id"]]["split"] == v["split"]
    splits = {mid: e["split"] for mid, e in m["music"].items()}
    assert sorted(splits.values()) == ["test", "train", "train"]
    assert json.loads((tiny_store / "extract_config.json").read_text())["short_side"] == 48
    assert not list(tiny_store.rglob(".*"))  # no temp files


def test_flow_is_larger_on_the_dancer_than_on_the_background(tiny_store):
    store = Store(tiny_store)
    for v in store.videos():
        flow = np.asarray(store.flows(v["video_id"]), dtype=np.float32)
        joints = store.joints(v["video_id"])
        magnitude = np.linalg.norm(flow, axis=1)
        on, off = [], []
        for t in range(30, 360, 15):
            body = np.zeros((48, 48), np.uint8)
            for a, b in BONES:
                cv2.line(body, tuple(joints[t, a].round().astype(int)), tuple(joints[t, b].round().astype(int)), 1, 3)
            background = cv2.dilate(body, np.ones((11, 11), np.uint8)) == 0
            on.append(magnitude[t][body > 0].mean())
            off.append(magnitude[t][background].mean())
        assert np.mean(on) > 5 * np.mean(off), v["video_id"]


def _true_beat_frames(corpus, music_id):
    """The beats the track was synthesised with (its .json), in frames."""
    truth = json.loads((corpus / "music" / f"{music_id}.json").read_text())
    return np.round(np.array(truth["beat_times"]) * 60).astype(int)


def test_dataset_motion_follows_its_own_music(tiny_corpus, tiny_store):
    store = Store(tiny_store)
    bpm = {mid: store.music(mid).bpm for mid in store.manifest["music"]}
    own_detected, other_detected = [], []
    for v in store.videos():
        beats = kinematic_beats(store.joints(v["video_id"]))
        # Synthetic tracks all start on a beat, so a song of the same tempo shares the beat grid:
        # compare with the songs of another tempo only.
        others = [mid for mid in bpm if abs(bpm[mid] - bpm[v["music_id"]]) > 2]
        assert others, "the tiny corpus should have songs of different tempos"
        own = beat_align_score(beats, _true_beat_frames(tiny_corpus, v["music_id"]))
        other = max(beat_align_score(beats, _true_beat_frames(tiny_corpus, mid)) for mid in others)
        assert own > 0.5 and own > other + 0.2, (v["video_id"], own, other)
        # The same against the beats the music features found (librosa), over the corpus.
        own_detected.append(beat_align_score(beats, store.music(v["music_id"]).beats))
        other_detected += [beat_align_score(beats, store.music(mid).beats) for mid in others]
    assert np.mean(own_detected) > np.mean(other_detected) + 0.15, (own_detected, other_detected)


def test_stored_size_and_flow_resize():
    assert stored_size(1920, 1080, 64) == (114, 64)
    assert stored_size(96, 128, 48) == (48, 64)
    flow = np.empty((2, 2, 96, 128), np.float32)
    flow[:, 0], flow[:, 1] = 3.0, -2.0
    small = resize_flow(flow, 64, 32)
    assert small.shape == (2, 2, 32, 64)
    np.testing.assert_allclose(small[:, 0], 1.5, atol=1e-5)  # x: 3 * 64/128
    np.testing.assert_allclose(small[:, 1], -2.0 / 3, atol=1e-5)  # y: -2 * 32/96


def test_other_frame_rates_are_resampled_to_60(tmp_path):
    frames = [np.full((32, 32, 3), i * 8, np.uint8) for i in range(30)]
    synth_dancer.write_video(tmp_path / "v30.mp4", iter(frames), 32, 32, fps=30)
    out = list(read_frames(tmp_path / "v30.mp4"))
    assert len(out) == 60
    levels = [int(f.mean().round()) for f in out]
    assert levels[0] == levels[1] and levels[2] == levels[3] and levels[1] < levels[2]


def _small_corpus(tiny_corpus, dest, n_videos):
    (dest / "videos").mkdir(parents=True)
    shutil.copytree(tiny_corpus / "music", dest / "music")
    shutil.copytree(tiny_corpus / "joints", dest / "joints")
    videos = sorted((tiny_corpus / "videos").glob("*.mp4"))[:n_videos]
    for v in videos:
        shutil.copy(v, dest / "videos" / v.name)
    return videos


def test_corrupt_video_is_reported_and_skipped(tiny_corpus, tmp_path, capsys):
    _small_corpus(tiny_corpus, tmp_path / "c", 1)
    (tmp_path / "c" / "videos" / "gLO_sBM_c01_d09_mLO0_ch01.mp4").write_bytes(b"not a video" * 100)
    (tmp_path / "c" / "music" / "mLO0.wav").write_bytes(b"")  # the music of the broken video
    # A good video whose music is broken: skipped too, for want of music features.
    good = next((tmp_path / "c" / "videos").glob("gBR*.mp4"))
    shutil.copy(good, tmp_path / "c" / "videos" / "gKR_sBM_c01_d09_mKR0_ch01.mp4")
    (tmp_path / "c" / "music" / "mKR0.wav").write_bytes(b"RIFF not really")
    code = main(["--corpus", str(tmp_path / "c"), "--out", str(tmp_path / "s"), "--short-side", "24"])
    captured = capsys.readouterr()
    assert code == 0
    assert "gLO_sBM_c01_d09_mLO0_ch01" in captured.err and "mKR0" in captured.err and "2 skipped" in captured.out
    store = Store(tmp_path / "s")
    assert [v["video_id"] for v in store.videos()] == [good.stem]
    skipped = {s["video_id"]: s["reason"] for s in store.manifest["skipped"]}
    assert set(skipped) == {"gLO_sBM_c01_d09_mLO0_ch01", "gKR_sBM_c01_d09_mKR0_ch01"}
    assert "mKR0.wav" in skipped["gKR_sBM_c01_d09_mKR0_ch01"]
    assert set(store.manifest["music"]) == {store.videos()[0]["music_id"]}


def test_killed_extraction_resumes_to_a_complete_store(tiny_corpus, tmp_path):
    _small_corpus(tiny_corpus, tmp_path / "c", 6)
    out = tmp_path / "s"
    command = [sys.executable, "-m", "dance.data.extract", "--corpus", str(tmp_path / "c"), "--out", str(out),
               "--short-side", "32", "--chunk", "8"]  # fmt: skip
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    finished = lambda: sorted(p.name for p in (out / "flows").glob("[!.]*.npy"))  # not temp files
    while not finished() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.01)
    assert proc.poll() is None, "extraction finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = finished()
    assert 1 <= len(done) < 6 and not (out / "manifest.json").exists()
    with pytest.raises(StoreError, match="not a complete store"):
        Store(out)
    first_mtime = (out / "flows" / done[0]).stat().st_mtime_ns

    rerun = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    store = Store(out)
    assert len(store.videos()) == 6
    for v in store.videos():
        assert store.flows(v["video_id"]).shape == (360, 2, 32, 32)
        store.music(v["music_id"])
    assert (out / "flows" / done[0]).stat().st_mtime_ns == first_mtime  # finished work was kept
    assert not list(out.rglob(".*"))


def test_flow_threads_change_nothing_that_is_stored(tiny_corpus, tmp_path):
    """--threads spreads a call's pairs over DIS objects on several threads: the store must be the
    same bit for bit, and a store may be finished with another thread count (it is run-only)."""
    _small_corpus(tiny_corpus, tmp_path / "c", 2)
    stores = {}
    for threads in ("1", "3"):
        out = tmp_path / f"s{threads}"
        assert main(["--corpus", str(tmp_path / "c"), "--out", str(out), "--short-side", "32", "--chunk", "16", "--threads", threads]) == 0
        stores[threads] = out
    one, three = (Store(stores[t]) for t in ("1", "3"))
    assert one.manifest["backend_options"] == three.manifest["backend_options"] == {"preset": "medium"}
    for v in one.videos():
        assert np.array_equal(one.flows(v["video_id"]), three.flows(v["video_id"]))
    (stores["1"] / "manifest.json").unlink()  # unfinished: a rerun with 2 threads may finish it
    assert main(["--corpus", str(tmp_path / "c"), "--out", str(stores["1"]), "--short-side", "32", "--threads", "2"]) == 0


def test_cli_help_and_errors(tiny_corpus, tiny_store, tmp_path, capsys):
    helped = subprocess.run([sys.executable, "-m", "dance.data.extract", "--help"], capture_output=True, text=True)
    assert helped.returncode == 0
    for flag in ("--corpus", "--out", "--backend", "--preset", "--dis-finest-scale", "--raft-model", "--raft-weights", "--raft-updates",
                 "--device", "--short-side", "--chunk", "--threads", "--test-fraction", "--seed", "--situation", "--camera",
                 "--strict"):  # fmt: skip
        assert flag in helped.stdout
    # 2: the command line is wrong whatever is on disk; 1: the work failed on what it found.
    for args, message, status in [
        (["--corpus", str(tmp_path / "missing")], "does not exist", 1),
        (["--corpus", str(tiny_corpus), "--backend", "raft"], "needs weights", 2),
        (["--corpus", str(tiny_corpus), "--out", str(tiny_store), "--short-side", "32"], "other settings", 1),
        (["--corpus", str(tiny_corpus), "--test-fraction", "1.5"], "test_fraction", 2),
        (["--corpus", str(tiny_corpus), "--threads", "-1"], "--threads must be >= 0", 2),
    ]:
        code = main(["--out", str(tmp_path / "s"), *args])
        assert code == status and message in capsys.readouterr().err


@pytest.mark.parametrize("flow_side", [None, 64])
def test_a_translating_texture_is_stored_at_the_rescaled_speed(tmp_path, flow_side):
    # Content moving 2 px/frame at 128 px is 0.5 px/frame when stored at 32 px, whatever size the
    # flow was computed at.
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (128, 400)).astype(np.float32), (0, 0), 2.5)
    texture = ((texture - texture.min()) / np.ptp(texture) * 255).astype(np.uint8)
    frames = [np.repeat(texture[:, 200 - 2 * t : 328 - 2 * t, None], 3, axis=2) for t in range(40)]
    corpus = tmp_path / "c"
    synth_dancer.write_video(corpus / "videos" / "gBR_sBM_c01_d01_mBR0_ch01.mp4", iter(frames), 128, 128)
    synth_track(corpus / "music" / "mBR0.wav", 80, "BR", 2.0, seed=0)
    args = ["--corpus", str(corpus), "--out", str(tmp_path / "s"), "--short-side", "32", "--test-fraction", "0"]
    assert main(args + ([] if flow_side is None else ["--flow-side", str(flow_side)])) == 0
    flow = Store(tmp_path / "s").flows("gBR_sBM_c01_d01_mBR0_ch01")[1:, :, 4:-4, 4:-4].astype(np.float32)
    assert abs(np.median(flow[:, 0]) - 0.5) < 0.08 and abs(np.median(flow[:, 1])) < 0.08
