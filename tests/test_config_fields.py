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

from logosp.config import Config, apply_overrides, config_from_dict, config_to_dict, get_preset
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
    "models": {"backend": ("torch", _training)},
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
    "felzenszwalb_n_neighbors": 6, "felzenszwalb_threshold": 0.05, "felzenszwalb_min_size": 5,
    "felzenszwalb_color_weight": 0.5,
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


def test_old_and_unknown_fields_are_refused():
    """Fields that were renamed or removed are unknown now: an override or a stored config
    that names one fails and says which fields the section has."""
    with pytest.raises(ConfigError, match=r"unknown field 'distill.voxel_size'; known: "
                                          r"epochs, batch_size, lr"):
        apply_overrides(BASE, ["distill.voxel_size=0.1"])
    with pytest.raises(ConfigError, match="unknown field 'grouper.affinity'"):
        apply_overrides(BASE, ["grouper.affinity=knn"])
    old = config_to_dict(BASE)
    old["grouper"]["max_nodes"] = old["grouper"].pop("max_graph_size")
    with pytest.raises(ConfigError, match=r"config.grouper: unknown field\(s\) \['max_nodes'\]"):
        config_from_dict(old)
    with pytest.raises(ConfigError, match="no section 'distil'"):
        apply_overrides(BASE, ["distil.epochs=3"])
    assert not hasattr(BASE, "num_classes")  # grouper.n_classes is the one class count


def test_felzenszwalb_fields_are_its_parameters():
    """``method=felzenszwalb`` gets exactly Felzenszwalb's defaults (its own n_neighbors,
    not region growing's), settable through its ``felzenszwalb_*`` fields; the other methods'
    parameters (which key stored superpoints) do not see those fields."""
    sp = BASE.superpoints
    fz = R(sp, method="felzenszwalb").params()
    assert fz == {"method": "felzenszwalb", "voxel_size": sp.voxel_size,
                  "min_points": sp.min_points, **DEFAULT_PARAMS["felzenszwalb"]}
    assert list(fz)[3:] == list(DEFAULT_PARAMS["felzenszwalb"])
    assert fz["n_neighbors"] == 10 and sp.n_neighbors == 15
    cfg = apply_overrides(BASE, ["superpoints.method=felzenszwalb",
                                 "superpoints.felzenszwalb_n_neighbors=6",
                                 "superpoints.felzenszwalb_threshold=0.05",
                                 "superpoints.felzenszwalb_min_size=5",
                                 "superpoints.felzenszwalb_color_weight=0.5",
                                 "superpoints.normal_radius=2.0"])
    p = cfg.superpoints.params()
    assert {k: p[k] for k in DEFAULT_PARAMS["felzenszwalb"]} == {
        "normal_radius": 2.0, "n_neighbors": 6, "threshold": 0.05, "min_size": 5,
        "color_weight": 0.5}
    for method in ("vccs_region_growing", "ransac_euclidean"):
        other = R(cfg.superpoints, method=method).params()
        assert other == R(BASE.superpoints, normal_radius=2.0, method=method).params()
        assert not any(k.startswith("felzenszwalb") for k in other)
    # What the other methods received before the felzenszwalb_* fields, to the key order
    # (stored superpoints are keyed by it).
    assert repr(R(sp, method="vccs_region_growing").params()) == (
        "{'method': 'vccs_region_growing', 'voxel_size': 0.05, 'min_points': 10, "
        "'voxel_resolution': 1.0, 'seed_resolution': 5.0, 'spatial_importance': 0.4, "
        "'normal_importance': 1.0, 'color_importance': 0.2, 'normal_radius': 3.0, "
        "'n_refine_iterations': 1, 'seed_components': False, 'n_neighbors': 15, "
        "'smoothness_threshold': 5.0, 'curvature_threshold': 1.0, 'color_threshold': 15.0, "
        "'n_superpoints': 1000, 'merge_color_weight': 1.0, 'merge_normal_weight': 0.5, "
        "'merge_planarity_weight': 0.5, 'merge_radius': None}")
    assert repr(R(sp, method="ransac_euclidean").params()) == (
        "{'method': 'ransac_euclidean', 'voxel_size': 0.05, 'min_points': 10, "
        "'distance_threshold': 0.2, 'cluster_radius': 0.2, 'ground_band': 0.15, "
        "'ground_slope': 40.0, 'normal_angle': 20.0, 'absorb_radius': 0.5}")
