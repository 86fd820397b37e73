"""Typed config: YAML load, dotted overrides, validation errors that name key and file."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from flownorm_vo.config import (
    Config,
    config_reference,
    dump_config,
    load_config,
    parse_override,
    to_dict,
)
from flownorm_vo.errors import ConfigError


def test_defaults_round_trip_through_yaml(tmp_path: Path) -> None:
    cfg = load_config()
    path = tmp_path / "config.yaml"
    dump_config(cfg, path)
    again = load_config(path)
    assert again == cfg
    assert yaml.safe_load(path.read_text()) == to_dict(cfg)


def test_yaml_then_overrides_in_order(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("dataset:\n  skip: 3\n  start: 10\nseed: 5\n")
    cfg = load_config(path, ["dataset.skip=4", "evaluation.align=se3"])
    assert cfg.dataset.skip == 4  # override wins over the file
    assert cfg.dataset.start == 10  # file wins over the default
    assert cfg.seed == 5
    assert cfg.evaluation.align == "se3"
    assert isinstance(cfg.evaluation.max_time_diff, float)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("dataset: {skipp: 3}\n", "unknown key 'dataset.skipp'"),
        ("dataset: {skip: 0}\n", "allowed range"),
        ("dataset: {skip: two}\n", "must be an integer"),
        ("evaluation: {align: affine}\n", "allowed values: 'sim3', 'se3', 'none'"),
        ("dataset: 3\n", "must be a mapping"),
        ("dataset: [\n", "invalid YAML"),
    ],
)
def test_file_errors_name_key_and_file(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert expected in str(info.value)
    assert str(path) in str(info.value)


def test_override_errors_name_the_override() -> None:
    with pytest.raises(ConfigError, match=r"'dataset.skip' \(from --set\) must be an integer"):
        load_config(None, ["dataset.skip=fast"])
    with pytest.raises(ConfigError, match="unknown key 'trackr'"):
        load_config(None, ["trackr.max_iterations=3"])
    with pytest.raises(ConfigError, match=r"init\.max_frames must be >= 1.*--set"):
        load_config(None, ["initializer.max_frames=0"])
    with pytest.raises(ConfigError, match=r"key\.sub=value"):
        load_config(None, ["dataset.skip"])


def test_missing_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.yaml")


def test_parse_override_values_are_yaml() -> None:
    assert parse_override("a.b=[1, 2]") == (["a", "b"], [1, 2])
    assert parse_override("x=null") == (["x"], None)
    assert parse_override("x=true") == (["x"], True)


def test_null_allowed_only_where_optional() -> None:
    assert load_config(None, ["dataset.end=null"]).dataset.end is None
    with pytest.raises(ConfigError):
        load_config(None, ["dataset.skip=null"])


def test_reference_covers_every_leaf() -> None:
    keys = [row[0] for row in config_reference(Config)]
    assert "dataset.skip" in keys and "evaluation.align" in keys and "seed" in keys
    assert len(keys) == len(set(keys))


def test_shipped_default_yaml_and_reference_are_current() -> None:
    """configs/default.yaml and docs/configuration.md are generated; they must not drift."""
    from flownorm_vo.commands import format_config_reference

    root = Path(__file__).resolve().parents[1]
    assert load_config(root / "configs" / "default.yaml") == load_config()
    assert (root / "docs" / "configuration.md").read_text() == format_config_reference(), (
        "regenerate: flownorm-vo config --reference > docs/configuration.md"
    )
