import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import soundfile as sf

from dance.data.aist import build_index, parse_name
from dance.data.synth import SynthConfig, build_corpus, main, plan_corpus


def _prior(music_id):
    """AIST prior tempo, worked out from the id by hand: m{GG}{k} -> 80 + 10k, mHO{k} -> 110 + 5k."""
    k = int(music_id[-1])
    return 110 + 5 * k if music_id[1:3] == "HO" else 80 + 10 * k


def test_corpus_is_in_the_aist_layout(tiny_corpus, tiny_config):
    videos = sorted((tiny_corpus / "videos").glob("*.mp4"))
    assert len(videos) == tiny_config.songs * tiny_config.dancers
    entries = build_index(tiny_corpus)  # no warnings: every name parses and has its music
    assert len(entries) == len(videos)
    for entry in entries:
        name = parse_name(entry.video.name)
        assert (name.situation, name.camera) == ("sBM", "c01") and name.music[1:3] == name.genre
        cap = cv2.VideoCapture(str(entry.video))
        assert cap.get(cv2.CAP_PROP_FPS) == 60
        assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (96, 96)
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 360
        joints = np.load(entry.joints)
        assert joints.shape == (360, 15, 2) and joints.dtype == np.float32
    assert len({e.music_id for e in entries}) == tiny_config.songs
    assert {parse_name(v.name).genre for v in videos} == set(tiny_config.genres)


def test_music_uses_the_aist_prior_tempo_of_its_id(tiny_corpus):
    for wav in (tiny_corpus / "music").glob("*.wav"):
        info = sf.info(wav)
        assert info.samplerate == 30720 and info.channels == 1 and abs(info.duration - 6.0) < 0.01
        truth = json.loads(wav.with_suffix(".json").read_text())
        assert truth["config"]["bpm"] == _prior(wav.stem)
        np.testing.assert_allclose(np.diff(truth["beat_times"]), 60 / _prior(wav.stem))


def test_same_dancer_performs_several_songs_and_plans_are_deterministic():
    config = SynthConfig(songs=6, dancers=2)
    plans = plan_corpus(config)
    assert plans == plan_corpus(config)
    assert plans != plan_corpus(SynthConfig(songs=6, dancers=2, seed=1))
    dancers = [p.dancer_index for p in plans]
    assert len(set(dancers)) == 6  # 12 videos, each dancer twice
    for song in {p.song.music_id for p in plans}:
        assert len({p.dancer_index for p in plans if p.song.music_id == song}) == 2
    assert len({p.video_id for p in plans}) == 12


def test_rebuild_is_a_no_op_and_other_settings_are_refused(tiny_corpus, tiny_config, capsys):
    before = {p: p.stat().st_mtime_ns for p in (tiny_corpus / "videos").iterdir()}
    build_corpus(tiny_corpus, tiny_config, progress=False)
    assert {p: p.stat().st_mtime_ns for p in (tiny_corpus / "videos").iterdir()} == before
    code = main(["--out", str(tiny_corpus), "--songs", "2", "--seconds", "6", "--size", "96"])
    assert code == 1 and "other settings" in capsys.readouterr().err


def test_cli_help_and_bad_input(tmp_path, capsys):
    helped = subprocess.run([sys.executable, "-m", "dance.data.synth", "--help"], capture_output=True, text=True)
    assert helped.returncode == 0
    for flag in ("--out", "--songs", "--dancers", "--seconds", "--size", "--seed", "--genres"):
        assert flag in helped.stdout
    for args, message in [
        (["--genres", "XX"], "unknown genre"),
        (["--songs", "7", "--genres", "BR"], "--songs must be"),
        (["--seconds", "1"], "at least 2"),
        (["--size", "33"], "even"),
    ]:
        assert main(["--out", str(tmp_path / "c"), *args]) == 2
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit) as exited:  # argparse's own usage error
        main(["--size", "abc"])
    assert exited.value.code == 2 and "size must be N or WxH" in capsys.readouterr().err


def test_held_out_songs_are_new_music_ids_and_leave_the_corpus_plan_as_it_was(tiny_corpus, tiny_config, tmp_path, capsys):
    out = tmp_path / "held-out"
    args = ["--songs", str(tiny_config.songs), "--seconds", str(tiny_config.seconds), "--size", "96", "--seed", str(tiny_config.seed),
            "--genres", *tiny_config.genres, "--held-out-songs", "2"]
    assert main(["--out", str(out), *args]) == 0
    assert "wrote 2 held-out songs" in capsys.readouterr().out
    corpus_ids = {wav.stem for wav in (tiny_corpus / "music").glob("*.wav")}
    held_out = sorted(out.glob("*.wav"))
    assert len(held_out) == 2 and not corpus_ids & {wav.stem for wav in held_out}
    assert not list(out.glob("videos")) and (out / "held_out_config.json").is_file()
    for wav in held_out:  # real songs at their ids' AIST tempo, as long as the corpus's
        assert abs(sf.info(wav).duration - tiny_config.seconds) < 0.01
        assert json.loads(wav.with_suffix(".json").read_text())["config"]["bpm"] == _prior(wav.stem)
    # The corpus is still what its own settings plan: asking for held-out songs moved none of it.
    assert {p.song.music_id for p in plan_corpus(tiny_config)} == corpus_ids
    # Every id of a genre used: refused with how many are left.
    assert main(["--out", str(tmp_path / "x"), "--songs", "5", "--genres", "BR", "--held-out-songs", "2"]) == 1
    assert "at most 1 held-out songs" in capsys.readouterr().err
