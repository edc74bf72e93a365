import json

import pytest

from logosp.config import (PRESETS, apply_overrides, config_from_dict, get_preset, load_config,
                           save_config)
from logosp.exceptions import ConfigError


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_validate_and_roundtrip(name, tmp_path):
    cfg = get_preset(name).validate()
    for ext in (".yaml", ".json"):
        p = tmp_path / f"c{ext}"
        save_config(cfg, p)
        assert load_config(p) == cfg


def test_paper_vs_authors_values():
    paper, code = get_preset("scannet-paper"), get_preset("scannet-authors_code")
    assert paper.grouper.gamma == 1.0 and code.grouper.gamma == pytest.approx(1 / 384)
    assert code.grouper.max_graph_size == 30000 and paper.grouper.max_graph_size is None
    assert paper.growing.schedule() == [80, 70, 60, 50, 40]
    assert code.growing.schedule() == [40]
    assert code.seed == 2022 and code.segment.batch_size == 10
    assert code.segment.train_centroids and not paper.segment.train_centroids
    assert get_preset("s3dis-authors_code").growing.schedule() == [80, 70, 60, 50, 40]
    assert get_preset("s3dis").grouper.n_groups == 10
    assert get_preset("nuscenes").projection.depth_ratio is None
    assert get_preset("nuscenes").network.input == "xyz"
    assert get_preset("nuscenes").network.voxel_size == 0.15


def test_overrides():
    cfg = apply_overrides(get_preset("scannet"), ["grouper.gamma=1/384", "segment.epochs=3",
                                                  "projection.depth_ratio=none",
                                                  "growing.regrow=false"])
    assert cfg.grouper.gamma == pytest.approx(1 / 384)
    assert cfg.segment.epochs == 3 and cfg.projection.depth_ratio is None
    assert cfg.growing.regrow is False
    with pytest.raises(ConfigError, match="unknown field"):
        apply_overrides(cfg, ["grouper.gama=1"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        apply_overrides(cfg, ["grouper.gamma"])
    with pytest.raises(ConfigError, match="cannot read 'abc' as int"):
        apply_overrides(cfg, ["segment.epochs=abc"])


@pytest.mark.parametrize("item,message", [
    # YAML reads 1.7 as a float; int(1.7) would silently train 1 epoch.
    ("segment.epochs=1.7", r"segment.epochs: cannot read 1.7 as int \(not a whole number\)"),
    ("segment.epochs=true", r"segment.epochs: cannot read True as int \(a bool is not"),
    ("segment.epochs='3.5'", r"segment.epochs: cannot read '3.5' as int"),
    ("segment.epochs=[3]", r"segment.epochs: cannot read \[3\] as int"),
    ("grouper.n_patterns=2.5", r"grouper.n_patterns: cannot read 2.5 as int or None"),
    ("grouper.gamma=yes", r"grouper.gamma: cannot read True as float \(a bool"),
    ("grouper.gamma=1/0", r"grouper.gamma: cannot read '1/0' as float \(division by zero\)"),
    ("grouper.gamma=1/2/3", r"grouper.gamma: cannot read '1/2/3' as float"),
    ("growing.regrow=2", r"growing.regrow: cannot read 2 as bool"),
    ("growing.regrow=maybe", r"growing.regrow: cannot read 'maybe' as bool"),
    ("segment.schedule=5", r"segment.schedule: cannot read 5 as str"),
    ("superpoints.method=[a/b]", r"superpoints.method: cannot read \['a/b'\] as str"),
    ("projection.input_size=[448, 602, 3]",
     r"projection.input_size: cannot read \[448, 602, 3\] as \(int, int\) or None "
     r"\(expected 2 values, got 3\)"),
    ("projection.input_size=448x60.5", r"projection.input_size: cannot read '448x60.5'"),
    ("segment.epochs=[1", r"override 'segment.epochs=\[1': cannot parse the value as YAML"),
])
def test_overrides_refuse_values_of_another_type(item, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(get_preset("scannet"), [item])


def test_override_values_are_yaml_slashes_included():
    base = get_preset("scannet")
    cfg = apply_overrides(base, ["grouper.gamma=1/384", "segment.epochs=2.0",
                                 "growing.regrow=off", "projection.input_size=448x602",
                                 "grouper.n_patterns=null", "superpoints.merge_radius=none",
                                 "distill.lr=1e-2", "grouper.random_state=7"])
    assert cfg.grouper.gamma == 1 / 384 and cfg.segment.epochs == 2
    assert isinstance(cfg.segment.epochs, int) and cfg.growing.regrow is False
    assert cfg.projection.input_size == (448, 602) and cfg.grouper.n_patterns is None
    assert cfg.superpoints.merge_radius is None and cfg.distill.lr == 0.01
    assert cfg.grouper.random_state == 7
    assert apply_overrides(base, ["projection.input_size=[448, 602]"]).projection.input_size \
        == (448, 602)
    # A value with '/' goes through YAML like any other: a quoted fraction is still one, and
    # a string field keeps its slashes.
    assert apply_overrides(base, ["grouper.gamma='1/4'"]).grouper.gamma == 0.25
    assert apply_overrides(base, ["preset=runs/mine"]).preset == "runs/mine"


def test_config_files_are_read_strictly(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("preset: scannet-paper\nsegment:\n  epochs: 1.7\n")
    with pytest.raises(ConfigError, match=r"config.segment.epochs: cannot read 1.7 as int"):
        load_config(p)
    p.write_text("preset: scannet-paper\ngrouper:\n  gamma: 1/384\n  n_groups: 40.0\n")
    cfg = load_config(p)
    assert cfg.grouper.gamma == 1 / 384 and cfg.grouper.n_groups == 40


def test_bad_configs(tmp_path):
    with pytest.raises(ConfigError, match="unknown preset"):
        get_preset("scannet-fast")
    with pytest.raises(ConfigError, match="20 evaluated classes"):
        config_from_dict({"preset": "scannet-paper", "grouper": {"n_classes": 13}})
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"preset": "demo", "segment": {"lr": -1}}))
    with pytest.raises(ConfigError, match="segment.lr must be > 0"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match="segment.class_balance must be >= 0"):
        config_from_dict({"preset": "demo-paper", "dataset": "demo", "grouper": {"n_classes": 12},
                          "segment": {"class_balance": -0.5}})
    with pytest.raises(ConfigError, match="segment.flip_p must be a probability"):
        config_from_dict({"preset": "demo-paper", "dataset": "demo", "grouper": {"n_classes": 12},
                          "segment": {"flip_p": 1.5}})
