"""The experiment dialect: ``base: other.yaml`` + changes resolve to the full configs they replaced, and
the base mechanism's errors name the file at fault."""

import json
from pathlib import Path

import pytest

from mmsf.config import ConfigError, load_config, read_config, to_dict
from mmsf.training.config import ExperimentConfig, FinetuneConfig

REPO = Path(__file__).resolve().parents[1]
EXPERIMENTS = REPO / "configs" / "experiments"
# The resolved configs of the experiments when each was a full file (before they stated a base).
RESOLVED = json.loads((Path(__file__).parent / "configs" / "experiments_resolved.json").read_text())
TYPES = {"ExperimentConfig": ExperimentConfig, "FinetuneConfig": FinetuneConfig}


def test_every_experiment_file_is_in_the_fixture():
    assert sorted(p.name for p in EXPERIMENTS.glob("*.yaml")) == sorted(RESOLVED)


@pytest.mark.parametrize("name", sorted(RESOLVED))
def test_an_experiment_resolves_to_its_former_full_config(name):
    expected = RESOLVED[name]
    config = load_config(EXPERIMENTS / name, TYPES[expected["type"]])
    assert to_dict(config) == expected["config"]


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def test_a_child_overrides_merge_mappings_and_replace_lists(tmp_path):
    write(tmp_path / "root.yaml", "a: {x: 1, y: [1, 2], z: {p: 1, q: 2}}\nb: 3\n")
    write(tmp_path / "mid.yaml", "base: root.yaml\na: {z: {q: 5}}\n")
    sub = tmp_path / "sub"
    sub.mkdir()
    child = write(sub / "child.yaml", "base: ../mid.yaml\na: {y: [7]}\nb: null\nc: new\n")
    assert read_config(child) == {"a": {"x": 1, "y": [7], "z": {"p": 1, "q": 5}}, "b": None, "c": "new"}


def test_an_unknown_key_in_a_child_is_reported_against_the_child(tmp_path):
    write(tmp_path / "base.yaml", (EXPERIMENTS / "synthetic_selfsup.yaml").read_text())
    child = write(tmp_path / "child.yaml", "base: base.yaml\noptimizer: {lr: 1.0e-4, momentum: 0.9}\n")
    with pytest.raises(ConfigError, match=r"child\.yaml: optimizer: unknown key\(s\) \['momentum'\]"):
        load_config(child, ExperimentConfig)
    top = write(tmp_path / "top.yaml", "base: base.yaml\nwarmup: 3\n")
    with pytest.raises(ConfigError, match=r"top\.yaml: unknown key\(s\) \['warmup'\]"):
        load_config(top, ExperimentConfig)


def test_a_bad_value_from_a_base_names_the_base(tmp_path):
    text = (EXPERIMENTS / "synthetic_selfsup.yaml").read_text().replace("  lr: 2.0e-4", "  lr: fast")
    write(tmp_path / "base.yaml", text)
    child = write(tmp_path / "child.yaml", "base: base.yaml\nrun: {seed: 4}\n")
    with pytest.raises(ConfigError, match=r"base\.yaml \(a base of .*child\.yaml\): optimizer\.lr: expected"):
        load_config(child, ExperimentConfig)


def test_a_base_cycle_is_an_error(tmp_path):
    write(tmp_path / "a.yaml", "base: b.yaml\nx: 1\n")
    write(tmp_path / "b.yaml", "base: a.yaml\ny: 2\n")
    loop = r"base: the base chain loops \(.*a\.yaml -> .*b\.yaml -> .*a\.yaml\)"
    with pytest.raises(ConfigError, match=loop):
        read_config(tmp_path / "a.yaml")
    write(tmp_path / "self.yaml", "base: self.yaml\n")
    with pytest.raises(ConfigError, match="loops"):
        read_config(tmp_path / "self.yaml")


def test_a_missing_or_malformed_base_is_an_error_naming_the_file(tmp_path):
    child = write(tmp_path / "child.yaml", "base: nowhere.yaml\nx: 1\n")
    with pytest.raises(ConfigError, match=r"child\.yaml: base: .*nowhere\.yaml not found"):
        read_config(child)
    bad = write(tmp_path / "bad.yaml", "base: [a.yaml]\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: base: expected a YAML file name"):
        read_config(bad)
