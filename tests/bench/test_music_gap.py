import numpy as np
import pytest

from bench.music_gap import SongSet, gap_rows, main


def _set(name, features, embeddings):
    return SongSet(name, features, embeddings, beats_per_s=[2.0] * len(features), peaks_per_s=[4.0] * len(features))


def test_gaps_of_a_copy_and_of_a_shifted_set_are_what_they_were_made_to_be():
    rng = np.random.default_rng(0)
    features = [rng.normal(size=(5000, 35)) for _ in range(2)]
    embeddings = [np.eye(8)[rng.integers(0, 4, 5000)] for _ in range(2)]  # train h^m use the first 4 axes only
    train = _set("train", features, embeddings)
    shifted = [f.copy() for f in features]
    for f in shifted:
        f[:, 1:21] += 2.0  # MFCC 2 standard deviations up
    elsewhere = [np.eye(8)[4 + rng.integers(0, 4, 5000)] for _ in range(2)]  # h^m orthogonal to every train frame
    same_row, far_row = gap_rows(train, [train, _set("far", shifted, elsewhere)])
    # A copy of the train songs: no shift beyond a song's sampling error (1 / sqrt(5000) SD), 2 % of
    # values outside their own 1-99 % range, every h^m found exactly.
    assert all(float(cell) <= 0.03 for cell in same_row[2:5]) and same_row[5] == "2.0" and same_row[-1] == "1.000"
    assert abs(float(far_row[3]) - 2.0) <= 0.03 and float(far_row[2]) <= 0.03 and float(far_row[4]) <= 0.03
    # MFCC values 2 SDs up lie above the 99th percentile (2.326) with P(Z > 0.326) = 0.372, the other
    # 13 of the 33 columns outside with 0.02: (20 * 0.372 + 13 * 0.02) / 33 = 23.3 %.
    assert float(far_row[5]) == pytest.approx(23.3, abs=1.0)
    assert far_row[-1] == "0.000" and far_row[6:8] == ["2.00", "4.00"]


def test_a_missing_model_folder_is_one_clear_error(tmp_path, capsys):
    assert main(["--model-dir", str(tmp_path / "none"), "--music", str(tmp_path)]) == 1
    assert "cannot load the reward model" in capsys.readouterr().err
