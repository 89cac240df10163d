"""The real-music test set builder on songs made here in both forms it reads: a Frets on Fire song
folder (ogg stems, a MIDI tempo map, song.ini) and an audio file with a beats file. The clicks
are put at known times, so every beat written is checked against where the click really is."""

import json

import mido
import numpy as np
import pytest
import soundfile as sf

from dance.data import real_music
from dance.data.real_music import RealMusicError, build, read_beats_file, tempo_map_beats

SR = 22050


def _midi(path, tempos_by_track: list[list[tuple[int, int]]], ticks_per_beat: int = 480) -> None:
    """A MIDI file whose track i holds set_tempo events at (absolute tick, microseconds per beat)."""
    song = mido.MidiFile(ticks_per_beat=ticks_per_beat)
    for tempos in tempos_by_track:
        track, tick = mido.MidiTrack(), 0
        for at, tempo in tempos:
            track.append(mido.MetaMessage("set_tempo", tempo=tempo, time=at - tick))
            tick = at
        track.append(mido.Message("note_on", note=60, velocity=64, time=10))
        song.tracks.append(track)
    song.save(str(path))


def _clicks(times: np.ndarray, seconds: float, amplitude: float = 0.5) -> np.ndarray:
    """Silence with a 5 ms decaying noise burst starting at each of ``times``."""
    y = np.zeros(int(seconds * SR), np.float32)
    burst = np.random.default_rng(0).standard_normal(int(0.005 * SR)) * np.exp(-np.linspace(0, 5, int(0.005 * SR)))
    for t in times:
        at = int(round(t * SR))
        y[at : at + len(burst)] += amplitude * burst[: len(y) - at].astype(np.float32)
    return y


@pytest.mark.parametrize(("tracks", "until", "expected"), [
    # 120 BPM from tick 0 on track 0, then 60 BPM from half a beat (tick 240) on track 1: the beat
    # at tick 480 comes 0.25 s (240 ticks at 120) + 0.5 s (240 ticks at 60) after the start.
    ([[(0, 500_000)], [(240, 1_000_000)]], 3.0, [0.0, 0.75, 1.75, 2.75]),
    # No tempo before tick 960: MIDI's default 120 BPM until then, 60 BPM after.
    ([[(960, 1_000_000)]], 3.0, [0.0, 0.5, 1.0, 2.0, 3.0]),
    # No tempo at all: 120 BPM throughout.
    ([[]], 2.0, [0.0, 0.5, 1.0, 1.5, 2.0]),
])
def test_tempo_map_beats_follow_the_tempo_events_of_every_track(tmp_path, tracks, until, expected):
    _midi(tmp_path / "notes.mid", tracks)
    np.testing.assert_allclose(tempo_map_beats(tmp_path / "notes.mid", until), expected, atol=1e-9)


def test_beats_files_take_the_first_column_sorted_and_name_a_bad_line(tmp_path):
    good = tmp_path / "good.beats"
    good.write_text("# time beat\n1.5,1\n0.5 3\n\n1.0\t2\n")
    np.testing.assert_array_equal(read_beats_file(good), [0.5, 1.0, 1.5])
    bad = tmp_path / "bad.txt"
    bad.write_text("0.5\n1.0\nbeat\n")
    with pytest.raises(RealMusicError, match=r"bad.txt:3: expected a time in seconds, got 'beat'"):
        read_beats_file(bad)
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    with pytest.raises(RealMusicError, match="no beat times"):
        read_beats_file(empty)


def _fof_song(folder, *, seconds: float, bpm: float, delay_ms: float, late_s: float, name: str = "Rock Song!") -> np.ndarray:
    """A Frets on Fire folder: a tone in song.ogg, clicks in drums.ogg ``late_s`` after the tempo
    map's beats shifted by song.ini's delay; returns the click times."""
    folder.mkdir(parents=True)
    _midi(folder / "notes.mid", [[(0, round(60e6 / bpm))]])
    (folder / "song.ini").write_text(f"[song]\nname = {name}\ndelay = {delay_ms:g}\n")
    clicks = np.arange(0, seconds, 60 / bpm) + delay_ms / 1000 + late_s
    clicks = clicks[clicks < seconds - 0.01]
    tone = 0.2 * np.sin(2 * np.pi * 220 * np.arange(int(seconds * SR)) / SR).astype(np.float32)
    sf.write(folder / "song.ogg", tone, SR, format="OGG", subtype="VORBIS")
    sf.write(folder / "drums.ogg", _clicks(clicks, seconds), SR, format="OGG", subtype="VORBIS")
    return clicks


def test_a_song_folder_and_a_beats_file_become_excerpts_with_the_beats_where_the_clicks_are(tmp_path):
    songs, out = tmp_path / "songs", tmp_path / "out"
    # The chart's grid is 30 ms early against its drums: the default moves tempo maps onto them.
    clicks = _fof_song(songs / "pack" / "rock", seconds=20.0, bpm=100.0, delay_ms=40.0, late_s=0.030)
    # A beats file 20 ms early against its clicks: reported, but beats files are kept as given.
    other_clicks = np.arange(0.25, 12.0, 0.5)
    sf.write(songs / "Other Song.wav", _clicks(other_clicks, 12.0), SR)
    (songs / "Other Song.beats").write_text("".join(f"{t - 0.020:.4f}\n" for t in other_clicks))

    excerpts = {e.name: e for e in build(songs, out, start=5.0, seconds=10.0, align="tempo-maps", max_shift_ms=80.0)}
    # The onset envelope peaks a few ms into a click (4 ms here): 8 ms of slack, against the 20-30 ms
    # that a missing or wrong shift would leave and the F-measure's +-70 ms window.
    slack_s = 0.008

    assert set(excerpts) == {"rock_song", "other_song"}
    rock, other = excerpts["rock_song"], excerpts["other_song"]
    assert (rock.reference, rock.start, rock.seconds, rock.phase_applied) == ("tempo map", 5.0, 10.0, True)
    assert rock.phase_shift_ms == pytest.approx(30.0, abs=1000 * slack_s)
    audio, sr = sf.read(out / "rock_song.wav")
    assert sr == SR and len(audio) == 10 * SR
    expected = clicks[(clicks >= 5.0) & (clicks < 15.0)] - 5.0
    written = read_beats_file(out / "rock_song.beats")
    assert len(written) == len(expected) == rock.n_beats
    np.testing.assert_allclose(written, expected, atol=slack_s)
    assert rock.bpm == pytest.approx(100.0, abs=0.5)

    # 12 s of song: the excerpt starts at 2 s, so that 10 s of it fit.
    assert (other.reference, other.start, other.seconds, other.phase_applied) == ("beats file", 2.0, 10.0, False)
    assert other.phase_shift_ms == pytest.approx(20.0, abs=1000 * slack_s)
    given = other_clicks - 0.020
    np.testing.assert_allclose(read_beats_file(out / "other_song.beats"), given[(given >= 2.0) & (given < 12.0)] - 2.0, atol=1e-4)

    manifest = json.loads((out / "manifest.json").read_text())
    assert {s["name"]: s["phase_applied"] for s in manifest["songs"]} == {"rock_song": True, "other_song": False}
    assert (manifest["start"], manifest["seconds"], manifest["align"]) == (5.0, 10.0, "tempo-maps")


def test_two_songs_with_one_file_name_are_refused_before_anything_is_written(tmp_path, capsys):
    songs, out = tmp_path / "songs", tmp_path / "out"
    for folder in ("a", "b"):
        (songs / folder).mkdir(parents=True)
        sf.write(songs / folder / ("Song.wav" if folder == "a" else "song.wav"), _clicks([0.5, 1.0], 2.0), SR)
        (songs / folder / ("Song.beats" if folder == "a" else "song.beats")).write_text("0.5\n1.0\n")
    assert real_music.main(["--songs", str(songs), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "['song']" in err and "rename one" in err and "Traceback" not in err
    assert not out.exists()


def test_a_bad_song_ini_is_named_and_a_latin1_name_is_read(tmp_path, capsys):
    songs = tmp_path / "songs"
    _fof_song(songs / "x", seconds=3.0, bpm=120.0, delay_ms=0.0, late_s=0.0)
    (songs / "x" / "song.ini").write_text("[song]\ndelay = soon\n")
    assert real_music.main(["--songs", str(songs), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert "song.ini: delay must be a number of milliseconds, got 'soon'" in err and "Traceback" not in err
    (songs / "x" / "song.ini").write_text("delay = 0\n")  # no [song] section
    assert real_music.main(["--songs", str(songs), "--out", str(tmp_path / "out")]) == 1
    assert "not a readable song.ini" in capsys.readouterr().err

    (songs / "x" / "song.ini").write_bytes("[song]\nname = Caf\u00e9 Blues\ndelay = 0\n".encode("latin-1"))
    assert real_music.main(["--songs", str(songs), "--out", str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "caf_blues.wav").is_file()


def test_help_lists_the_two_forms_of_song():
    text = real_music.build_parser().format_help()
    assert "a Frets on Fire song folder" in text and "a beats file of the same stem" in text
