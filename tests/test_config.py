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
