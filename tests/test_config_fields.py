"""No switch that does nothing: every config field, set to a value other than its default,
changes what the stage it belongs to receives.

Each stage takes its settings from the config in one place, and these tests read that
place: the features stage's keyword arguments (``projection_settings``), the superpoint
method's parameters (``SuperpointConfig.params``), the round schedule and pseudo-label
settings, the grouper the pipeline builds (``make_grouper``), and a training phase's
settings (``phase_settings``). A new field without a reader fails ``test_every_field_is_probed``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from logosp.config import Config, RENAMED_FIELDS, apply_overrides, config_from_dict, \
    config_to_dict, get_preset
from logosp.exceptions import ConfigError
from logosp.features.extract import projection_settings
from logosp.grouping import group_superpoints, make_grouper
import logosp.grouping.superpoint_table as table
from logosp.superpoints import DEFAULT_PARAMS
from logosp.training.phase import phase_settings
from logosp.training.pseudo_labels import pseudo_label_settings
from logosp.training.schedule import round_schedule

R = dataclasses.replace
BASE = get_preset("scannet-paper")


def _with(section: str, name: str, value) -> Config:
    return R(BASE, **{section: R(getattr(BASE, section), **{name: value})})


def _superpoints(cfg):
    # The config's own method's parameters, and what each method would take from it.
    return {"own": cfg.superpoints.params(),
            **{m: R(cfg.superpoints, method=m).params() for m in DEFAULT_PARAMS}}


def _grouping(cfg):
    g = cfg.grouper
    return {m: make_grouper(m, g).get_params() for m in ("sparse", "dense")}


def _training(cfg):
    return {"distill": phase_settings(cfg, "distill"), "segment": phase_settings(cfg, "segment", 0),
            "schedule": round_schedule(cfg), "pseudo_labels": pseudo_label_settings(cfg, 0)}


#: section -> field -> (non-default value, what the field's stage receives). ``None`` as
#: the probe means: read through ``_training``.
PROBES = {
    "projection": {"input_size": ((448, 602), projection_settings),
                   "border": (3, projection_settings),
                   "depth_ratio": (None, projection_settings),
                   "frame_stride": (2, projection_settings),
                   "mode": ("bicubic", projection_settings)},
    "superpoints": {f.name: None for f in dataclasses.fields(BASE.superpoints)},
    "growing": {"m_first": (60, _training), "m_last": (30, _training), "rounds": (3, _training),
                "epochs_per_round": (7, _training), "regrow": (False, _training),
                "grow": (False, _training),
                "hold_last_round": (True, lambda c: round_schedule(
                    R(c, segment=R(c.segment, epochs=60))))},
    "grouper": {"n_classes": (12, _grouping), "n_groups": (40, _grouping),
                "solver": ("lobpcg", _grouping), "gamma": (0.5, _grouping),
                "n_neighbors": (7, _grouping), "energy": (0.9, _grouping),
                "n_patterns": (60, _grouping), "dtype": ("float32", _grouping),
                "max_graph_size": (1000, _grouping), "n_init": (3, _grouping),
                "random_state": (5, _grouping), "warm_start": (True, _training)},
    "network": {"voxel_size": (0.1, _training), "input": ("xyz", _training),
                "poly_power": (0.5, _training)},
    "distill": {"epochs": (5, _training), "batch_size": (2, _training), "lr": (1e-2, _training)},
    "segment": {"epochs": (50, _training), "batch_size": (2, _training), "lr": (1e-3, _training),
                "logit_scale": (3.0, _training), "schedule": ("poly", _training),
                "elastic": (True, _training), "flip_p": (0.5, _training),
                "train_centroids": (True, _training), "class_balance": (0.5, _training)},
}
#: Superpoint fields: a non-default value per field (the method that reads it is searched).
SUPERPOINT_VALUES = {
    "method": "felzenszwalb", "voxel_size": 0.1, "voxel_resolution": 2.0,
    "seed_resolution": 8.0, "spatial_importance": 0.5, "normal_importance": 2.0,
    "color_importance": 0.5, "normal_radius": 2.0, "n_refine_iterations": 2,
    "n_neighbors": 12, "smoothness_threshold": 4.0, "curvature_threshold": 0.5,
    "color_threshold": 25.0, "seed_components": True, "n_superpoints": 100,
    "merge_color_weight": 2.0, "merge_normal_weight": 1.0, "merge_planarity_weight": 1.0,
    "merge_radius": 2.0, "distance_threshold": 0.3, "cluster_radius": 0.5, "min_points": 5,
    "ground_band": 0.3, "ground_slope": 30.0, "normal_angle": 30.0, "absorb_radius": 1.0,
}


def test_every_field_is_probed():
    for f in dataclasses.fields(Config):
        if f.name in ("dataset", "preset", "seed"):
            continue
        assert f.name in PROBES, f"config section {f.name!r} has no probe in {__file__}"
        fields = {x.name for x in dataclasses.fields(getattr(BASE, f.name))}
        assert fields == set(PROBES[f.name]), (
            f"{f.name}: fields without a probe {sorted(fields - set(PROBES[f.name]))}; "
            f"probes of fields that are gone {sorted(set(PROBES[f.name]) - fields)}")
    assert set(SUPERPOINT_VALUES) == set(PROBES["superpoints"])


@pytest.mark.parametrize("section,name", [(s, n) for s, fields in PROBES.items()
                                          for n in fields if s != "superpoints"])
def test_each_field_reaches_its_stage(section, name):
    value, probe = PROBES[section][name]
    assert getattr(getattr(BASE, section), name) != value, "pick a non-default value"
    changed = _with(section, name, value)
    assert probe(changed) != probe(BASE), f"{section}.{name}={value!r} changes nothing"


@pytest.mark.parametrize("name", sorted(SUPERPOINT_VALUES))
def test_each_superpoint_field_reaches_a_method(name):
    value = SUPERPOINT_VALUES[name]
    assert getattr(BASE.superpoints, name) != value
    assert _superpoints(_with("superpoints", name, value)) != _superpoints(BASE), \
        f"superpoints.{name}={value!r} reaches no method's parameters"


def test_kmeans_grouping_reads_its_fields(monkeypatch):
    # The K-means grouping reads n_classes, n_init and random_state (not only the GFT paths).
    seen = {}

    def fake(features, n_clusters, random_state=0, n_init=10, sample_weight=None):
        seen.update(n_clusters=n_clusters, random_state=random_state, n_init=n_init)
        return np.zeros(len(features), np.int64), np.eye(n_clusters, features.shape[1])

    monkeypatch.setattr(table, "kmeans_centroids", fake)
    g = R(BASE.grouper, n_classes=4, n_init=3, random_state=7)
    group_superpoints("kmeans", np.eye(6, 8, dtype=np.float32), g)
    assert seen == {"n_clusters": 4, "random_state": 7, "n_init": 3}


def test_top_level_fields():
    assert phase_settings(R(BASE, seed=3), "distill") != phase_settings(BASE, "distill")
    with pytest.raises(ConfigError, match="dataset 's3dis' has 12 evaluated classes"):
        R(BASE, dataset="s3dis").validate()
    with pytest.raises(ConfigError, match="^mine: grouper.n_groups"):
        R(BASE, preset="mine", grouper=R(BASE.grouper, n_groups=0)).validate()


def test_moved_fields_keep_their_old_keys():
    """``distill.voxel_size`` and the old grouper names still work as overrides and in
    configs saved before the move (checkpoints), with the same meaning."""
    cfg = apply_overrides(BASE, ["distill.voxel_size=0.1", "distill.input=xyz",
                                 "grouper.max_nodes=500", "grouper.kmeans_n_init=3",
                                 "distill.epochs=7", "segment.epochs=9", "growing.rounds=2",
                                 "growing.epochs_per_round=4"])
    assert cfg.network.voxel_size == 0.1 and cfg.network.input == "xyz"
    assert cfg.grouper.max_graph_size == 500 and cfg.grouper.n_init == 3
    assert (cfg.distill.epochs, cfg.segment.epochs) == (7, 9)
    assert (cfg.growing.rounds, cfg.growing.epochs_per_round) == (2, 4)
    old = config_to_dict(BASE)
    net = old.pop("network")
    old["distill"].update(voxel_size=net["voxel_size"], input=net["input"],
                          poly_power=net["poly_power"])
    old["grouper"]["max_nodes"] = old["grouper"].pop("max_graph_size")
    old["grouper"]["kmeans_n_init"] = old["grouper"].pop("n_init")
    old["grouper"].update(affinity="dense", solver="eigh")
    old["segment"]["max_range"] = None
    old["projection"]["frame_stride"] = 20
    # What the sparse path ran then: ARPACK (the default has since become the filter).
    ran = dataclasses.replace(BASE, grouper=dataclasses.replace(BASE.grouper, solver="arpack"))
    assert config_from_dict(old) == ran
    assert set(RENAMED_FIELDS) >= {"distill.voxel_size", "grouper.max_nodes"}
    with pytest.raises(ConfigError, match="grouper.affinity was removed"):
        apply_overrides(BASE, ["grouper.affinity=knn"])
