"""Superpoints over a scene store: Ray tasks, resume, failures by name, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from logosp.cli import main
from logosp.config import SuperpointConfig
from logosp.data.store import SceneStore
from logosp.data.synthetic import make_dataset
from logosp.distributed.superpoints import build_superpoints, superpoint_meta
from logosp.exceptions import InputError


@pytest.fixture()
def store(tmp_path):
    s = SceneStore(tmp_path / "store")
    for room in make_dataset(3, seed=0, n_points=6000, n_frames=1, image_size=(24, 32),
                             show_progress=False):
        s.write(room)
    return s


OUTDOOR = SuperpointConfig(method="ransac_euclidean")


def _ids(store):
    return {n: store.load_array(n, "superpoints") for n in store.names()}


def test_build_in_process_resume_and_meta(store):
    res = build_superpoints(store, use_ray=False)
    assert all(r.ok and not r.value["skipped"] for r in res)
    assert all(0 < r.value["purity"] <= 1 for r in res)
    meta = superpoint_meta("vccs_region_growing", 0.05, None, 10, 0)
    for name in store.names():
        assert store.has_array(name, "superpoints", meta)
        ids = store.load_array(name, "superpoints")
        assert ids.dtype == np.int64 and ids.shape == (store.info(name)["n_points"],)
    again = build_superpoints(store, use_ray=False)
    assert all(r.value["skipped"] for r in again)
    # Other settings are another result: recomputed, not skipped.
    other = build_superpoints(store, SuperpointConfig(seed_resolution=8.0), use_ray=False)
    assert not any(r.value["skipped"] for r in other)
    with pytest.raises(InputError, match="unknown parameter"):
        build_superpoints(store, {**SuperpointConfig().params(), "seed": 1}, use_ray=False)
    with pytest.raises(InputError, match="not in the store"):
        build_superpoints(store, use_ray=False, names=["nope"])


@pytest.mark.ray
def test_ray_workers_give_identical_ids_and_report_failures(store, ray_local, tmp_path):
    build_superpoints(store, OUTDOOR, use_ray=False)
    serial = _ids(store)
    res1 = build_superpoints(store, OUTDOOR, num_workers=1, overwrite=True)
    one = _ids(store)
    res2 = build_superpoints(store, OUTDOOR, num_workers=2, overwrite=True)
    two = _ids(store)
    assert all(r.ok for r in res1 + res2)
    for n in serial:
        assert np.array_equal(serial[n], one[n]) and np.array_equal(serial[n], two[n])
    # A corrupt scene fails by name; the others are computed.
    victim = store.names()[1]
    shard = store.path / "scenes" / victim / "points.parquet"
    shard.write_bytes(shard.read_bytes()[:100])
    res = build_superpoints(store, num_workers=2)
    bad = [r for r in res if not r.ok]
    assert [r.item for r in bad] == [victim] and "points.parquet" in bad[0].error
    assert sum(r.ok for r in res) == 2


def test_cli_superpoints(store, tmp_path, capsys):
    out = tmp_path / "report.json"
    rc = main(["superpoints", "--store", str(store.path), "--no-ray", "--dataset", "scannet",
               "--param", "seed_components=true", "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "3 computed" in text and "purity" in text
    rep = json.loads(out.read_text())
    assert rep["n_computed"] == 3 and rep["params"]["seed_components"] is True
    assert rep["superpoints_per_scene"]["mean"] > 5
    rc = main(["superpoints", "--store", str(store.path), "--no-ray", "--dataset", "scannet",
               "--param", "seed_components=true"])
    assert rc == 0 and "3 already done" in capsys.readouterr().out
    rc = main(["superpoints", "--store", str(store.path), "--no-ray", "--param", "bogus=1"])
    assert rc == 2 and "unknown parameter" in capsys.readouterr().err
    rc = main(["superpoints", "--store", str(tmp_path / "missing"), "--no-ray"])
    assert rc == 2
