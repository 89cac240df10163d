import pytest

from dance.reward.config import CONFIG_DIR, ConfigError, RewardConfig, config_names, load_config


def test_named_configs_are_found_by_name_and_by_path():
    assert {"paper", "small"} <= set(config_names())
    small = load_config("small")
    assert small.name == "small" and small.model.input_size == 64
    assert load_config(CONFIG_DIR / "small.yaml") == small


def test_config_round_trips_through_its_dict():
    paper = load_config("paper")
    assert RewardConfig.from_dict(paper.to_dict()) == paper


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("model:\n  widht: 3\n", "unknown model fields: \\['widht'\\]"),
        ("model:\n  flow_encoder: vgg\n", "resnet50, resnet18 or cnn"),
        ("model:\n  window: 60\n  music_patch: 4\n", "must be odd and divide"),
        ("model:\n  d_model: 100\n  n_heads: 8\n", "divisible by n_heads"),
        ("optimizer: {}\n", "unknown config sections"),
        ("train:\n  crop_min: 0\n", "crop_min"),
        ("train:\n  tempo_stretch: 0.5\n", "tempo_stretch"),
        ("model: [\n", "not valid YAML"),
    ],
)
def test_bad_config_files_are_refused_with_the_reason(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(path)


def test_unknown_names_list_the_known_ones():
    with pytest.raises(ConfigError, match="known names: .*paper.*small"):
        load_config("huge")
