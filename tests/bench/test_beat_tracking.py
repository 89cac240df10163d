"""bench.beat_tracking: its tempo verdicts and scores against hand-worked values, its errors, and
one small run end to end on a folder of songs with beats files written here."""

from __future__ import annotations

import signal

import numpy as np
import pytest
import soundfile as sf

from bench import beat_tracking
from bench.beat_tracking import main, reference_bpm, score, tempo_level
from dance.data.synth_music import synth_track


@pytest.fixture(autouse=True)
def _keep_sigterm():
    """``main`` installs the benchmarks' SIGTERM handler (exit 143) in this process; put pytest's
    back, or a later SIGTERM would end whatever test runs then instead of the session."""
    handler = signal.getsignal(signal.SIGTERM)
    yield
    signal.signal(signal.SIGTERM, handler)


@pytest.mark.parametrize("bpm, reference, verdict", [
    (96.5, 100.0, "ok"), (103.9, 100.0, "ok"), (95.0, 100.0, "x0.95"),
    (85.0, 170.0, "half"), (85.0, 160.0, "x0.53"),  # half time counts only above 160 BPM
    (200.0, 100.0, "x2.00"), (112.5, 170.0, "x0.66"),
])
def test_tempo_level(bpm, reference, verdict):
    assert tempo_level(bpm, reference) == verdict


def test_scores_of_a_grid_against_itself_and_its_off_beats():
    grid = np.arange(0.0, 30.0, 0.5)
    assert score(grid, grid) == (1.0, 1.0, 1.0)
    f, cmlt, amlt = score(grid, grid + 0.25)  # every beat 250 ms off: none within 70 ms
    assert f == 0.0 and cmlt == 0.0
    assert amlt >= 0.95  # AMLt accepts the off-beat grid (all but the edge beat continue it)
    assert reference_bpm(grid) == pytest.approx(120.0)


def test_a_folder_of_songs_with_beats_files(tmp_path):
    songs = tmp_path / "songs"
    songs.mkdir()
    track = synth_track(tmp_path / "song_a.wav", bpm=120, genre="PO", seconds=10, seed=2)
    y, sr = sf.read(track.path, dtype="float32")
    sf.write(songs / "song_a.flac", y, sr)
    (songs / "song_a.beats").write_text("\n".join(f"{t:.4f}" for t in track.beat_times))
    (songs / "no_beats.wav").write_bytes(track.path.read_bytes())  # skipped: nothing to score
    out = tmp_path / "report.md"
    assert main(["--songs", str(songs), "--speed-seconds", "0", "--out", str(out)]) == 0
    report = out.read_text()
    row = next(line for line in report.splitlines() if "| song_a |" in line)
    cells = [cell.strip() for cell in row.strip("|").split("|")]
    assert len(cells) == len(beat_tracking.HEADERS)
    assert cells[2] == "120.0" and cells[6] == "ok" and float(cells[8]) >= 0.9
    assert "no_beats" not in report
    assert out.with_suffix(".json").is_file()


def test_errors(tmp_path, capsys):
    assert main(["--speed-seconds", "0"]) == 2
    assert "nothing to measure" in capsys.readouterr().err
    assert main(["--songs", str(tmp_path), "--speed-seconds", "0"]) == 1
    assert "no audio file with a .beats or .txt file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--synthetic-seconds", "2"])
