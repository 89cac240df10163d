import warnings

import pytest

from dance.data.aist import AistError, AistName, AistWarning, build_index, parse_name, split_by_music


@pytest.mark.parametrize(
    "name,expected",
    [
        ("gBR_sBM_c01_d04_mBR0_ch01", AistName("BR", "sBM", "c01", ("d04",), "mBR0", "ch01")),
        ("gJS_sFM_c09_d02_mJS3_ch03.mp4", AistName("JS", "sFM", "c09", ("d02",), "mJS3", "ch03")),
        ("/data/aist/gPO_sGR_c01_d19_d20_d21_mPO3_ch01.mp4", AistName("PO", "sGR", "c01", ("d19", "d20", "d21"), "mPO3", "ch01")),
        ("gHO_sBM_c10_d20_mHO5_ch10", AistName("HO", "sBM", "c10", ("d20",), "mHO5", "ch10")),
    ],
)
def test_parses_real_aist_names(name, expected):
    assert parse_name(name) == expected


@pytest.mark.parametrize(
    "name",
    [
        "",
        "BR_sBM_c01_d04_mBR0_ch01",  # no g prefix
        "gBR_sBM_c1_d04_mBR0_ch01",  # one-digit camera
        "gBR_sBM_c01_mBR0_ch01",  # no dancer
        "gBR_sBM_c01_d04_mBR_ch01",  # music without its index
        "gXX_sBM_c01_d04_mXX0_ch01",  # not an AIST genre
        "gBR_sBM_c01_d04_mBR0_ch01_extra",
        "gbr_sBM_c01_d04_mBR0_ch01",
    ],
)
def test_rejects_malformed_names(name):
    with pytest.raises(ValueError):
        parse_name(name)


def _touch(path):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"")


@pytest.fixture
def folder(tmp_path):
    for stem in [
        "gBR_sBM_c01_d04_mBR0_ch01",
        "gBR_sBM_c01_d05_mBR1_ch02",
        "gBR_sBM_c02_d04_mBR0_ch01",  # other camera
        "gPO_sFM_c01_d01_mPO1_ch01",  # other situation
        "gLO_sBM_c01_d01_mLO9_ch01",  # music missing
        "not_an_aist_video",
    ]:
        _touch(tmp_path / "videos" / f"{stem}.mp4")
    for music in ["mBR0", "mBR1", "mPO1"]:
        _touch(tmp_path / "music" / f"{music}.wav")
    _touch(tmp_path / "joints" / "gBR_sBM_c01_d04_mBR0_ch01.npy")
    return tmp_path


def test_index_selects_pairs_and_warns(folder):
    with pytest.warns(AistWarning) as caught:
        entries = build_index(folder)
    messages = " | ".join(str(w.message) for w in caught)
    assert len(caught) == 2 and "mLO9.wav" in messages and "not_an_aist_video" in messages
    assert [e.video_id for e in entries] == ["gBR_sBM_c01_d04_mBR0_ch01", "gBR_sBM_c01_d05_mBR1_ch02"]
    assert entries[0].music == folder / "music" / "mBR0.wav"
    assert entries[0].joints == folder / "joints" / "gBR_sBM_c01_d04_mBR0_ch01.npy"
    assert entries[1].joints is None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AistWarning)
        assert len(build_index(folder, situation=None, camera=None)) == 4


def test_strict_mode_raises(folder):
    with pytest.raises(AistError, match="not_an_aist_video|mLO9"):
        build_index(folder, strict=True)
    with pytest.raises(AistError, match="does not exist"):
        build_index(folder / "missing")


def _entries(tmp_path, n_music, per_music):
    for k in range(n_music):
        genre = ["BR", "PO", "LO", "HO"][k % 4]
        _touch(tmp_path / "music" / f"m{genre}{k // 4}.wav")
        for d in range(per_music):
            _touch(tmp_path / "videos" / f"g{genre}_sBM_c01_d{d + 1:02d}_m{genre}{k // 4}_ch{k + 1:02d}.mp4")
    return build_index(tmp_path)


def test_split_keeps_each_song_on_one_side(tmp_path):
    entries = _entries(tmp_path, n_music=10, per_music=3)
    train, test = split_by_music(entries, 0.2, seed=1)
    train_ids, test_ids = {e.music_id for e in train}, {e.music_id for e in test}
    assert not train_ids & test_ids
    assert len(test_ids) == 2 and len(train_ids) == 8
    assert len(train) + len(test) == len(entries) == 30
    assert split_by_music(entries, 0.2, seed=1) == (train, test)
    splits = {frozenset(e.music_id for e in split_by_music(entries, 0.2, seed=s)[1]) for s in range(10)}
    assert len(splits) > 1  # the seed chooses the songs


def test_split_edge_cases(tmp_path):
    entries = _entries(tmp_path, n_music=2, per_music=1)
    train, test = split_by_music(entries, 0.01, seed=0)
    assert len({e.music_id for e in test}) == 1 and len(train) == 1
    train, test = split_by_music(entries, 0.0)
    assert test == [] and len(train) == 2
    train, test = split_by_music(entries[:1], 0.9)
    assert test == [] and len(train) == 1
    with pytest.raises(ValueError):
        split_by_music(entries, 1.0)
