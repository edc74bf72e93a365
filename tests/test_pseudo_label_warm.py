"""Warm starts across segmentation rounds: round r's patterns, carried over to round r + 1's
grown superpoints, start its eigensolver (``grouper.warm_start``)."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from logosp.config import apply_overrides, get_preset
from logosp.exceptions import InputError
from logosp.training.pseudo_labels import (
    load_pseudo_labels,
    make_pseudo_labels,
    patterns_path,
)
from logosp.training.spec import TrainSpec

NAMES = ("room_0000", "room_0001", "room_0002")

pytestmark = pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")


def _spec(store, run_dir, *over):
    # ~100 superpoints grown to fewer in round 1; few patterns so that the partial
    # eigensolver (not the small-problem dense solve) runs on graphs this small
    cfg = apply_overrides(get_preset("demo"), ["grouper.n_groups=6", "grouper.n_patterns=8",
                                               *over])
    return TrainSpec(cfg=cfg, store=str(store), names=NAMES, run_dir=str(run_dir),
                     grouper="sparse", distill=False)


def test_round_two_starts_from_round_one_patterns(tiny_demo_store, tmp_path):
    warm = _spec(tiny_demo_store, tmp_path / "warm", "grouper.warm_start=true")
    first = make_pseudo_labels(warm, 0, evaluate=False)
    assert "warm_start" not in first["grouping"]  # nothing to start from
    with np.load(patterns_path(warm.run_dir, 0)) as z:
        assert z["eigenvectors"].shape == (first["n_superpoints"], 8)
        assert z["eigenvectors"].dtype == np.float32
        assert z["rows"].max() == first["n_superpoints"] - 1
    second = make_pseudo_labels(warm, 1, evaluate=False)
    assert second["grouping"]["warm_start"] is True
    assert second["grouping"]["solver"] == "chebyshev"
    # the carried patterns start the filtered Lanczos (the cutoff is the cold rule's): the
    # first attempt held
    assert second["grouping"]["solver_info"]["attempts"] == 1
    assert second["n_superpoints"] < first["n_superpoints"]  # the superpoints grew

    cold = _spec(tiny_demo_store, tmp_path / "cold")  # the default: cold starts
    make_pseudo_labels(cold, 0, evaluate=False)
    assert not patterns_path(cold.run_dir, 0).exists()
    again = make_pseudo_labels(cold, 1, evaluate=False)
    assert "warm_start" not in again["grouping"]
    got = np.concatenate([load_pseudo_labels(warm.run_dir, 1)[0][n] for n in NAMES])
    ref = np.concatenate([load_pseudo_labels(cold.run_dir, 1)[0][n] for n in NAMES])
    keep = ref >= 0
    assert keep.mean() > 0.5
    assert adjusted_rand_score(ref[keep], got[keep]) >= 0.99


def test_unreadable_patterns_file_is_named(tiny_demo_store, tmp_path):
    spec = _spec(tiny_demo_store, tmp_path / "run", "grouper.warm_start=true")
    make_pseudo_labels(spec, 0, evaluate=False)
    path = patterns_path(spec.run_dir, 0)
    path.write_bytes(path.read_bytes()[:100])  # cut short
    with pytest.raises(InputError, match="patterns_r0.npz"):
        make_pseudo_labels(spec, 1, evaluate=False)


def test_patterns_of_other_scenes_are_not_used(tiny_demo_store, tmp_path):
    spec = _spec(tiny_demo_store, tmp_path / "run", "grouper.warm_start=true")
    make_pseudo_labels(spec, 0, evaluate=False)
    with np.load(patterns_path(spec.run_dir, 0)) as z:
        data = dict(z)
    data["names"] = np.array(["elsewhere"] * len(NAMES))
    with open(patterns_path(spec.run_dir, 0), "wb") as fh:
        np.savez(fh, **data)
    info = make_pseudo_labels(spec, 1, evaluate=False)
    assert "warm_start" not in info["grouping"]


def test_cold_runs_keep_the_hash_of_runs_made_before_warm_starts(tiny_demo_store, tmp_path):
    """A run made before ``grouper.warm_start`` existed resumes (same training hash) when the
    option is left off; turning it on is a different training."""
    import dataclasses

    from logosp.config import config_to_dict
    from logosp.models.checkpoint import config_hash
    from logosp.training.spec import training_hash

    spec = _spec(tiny_demo_store, tmp_path / "run")
    old_cfg = config_to_dict(spec.cfg)
    del old_cfg["grouper"]["warm_start"]
    for name in [k for k in old_cfg["superpoints"] if k.startswith("felzenszwalb_")]:
        del old_cfg["superpoints"][name]  # later fields too, read by that method only
    del old_cfg["models"]  # the backend section came later still (issue 33)
    old = config_hash({"cfg": old_cfg, "names": list(spec.names), "grouper": spec.grouper,
                       "distill": spec.distill, "planes": list(spec.model_planes)})
    assert training_hash(spec) == old
    warm = dataclasses.replace(spec, cfg=_spec(tiny_demo_store, tmp_path / "w",
                                               "grouper.warm_start=true").cfg)
    assert training_hash(warm) != old
