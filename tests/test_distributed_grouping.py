"""``grouper="distributed"``: the segmentation rounds' grouping on Ray workers, wired through
the pseudo-label step (TrainSpec.grouping), the dataset jobs' ``--grouper`` and
``logosp train``'s ``run.grouper``."""

from __future__ import annotations

import dataclasses
import functools
import shutil
from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from logosp.config import GrouperConfig, apply_overrides, get_preset
from logosp.distributed import DistributedSuperpointGrouping
from logosp.exceptions import ConfigError, InputError
from logosp.grouping import SuperpointGrouping, group_superpoints, make_unit_mixture
from logosp.distributed.pseudo_labels import map_scene_tasks
from logosp.pipeline.train import GROUPERS, with_grouping
from logosp.training.pseudo_labels import load_pseudo_labels, make_pseudo_labels
from logosp.training.spec import TrainSpec, check_spec

REPO = Path(__file__).resolve().parents[1]
NAMES = ("room_0000", "room_0001", "room_0002")


@pytest.fixture(scope="module")
def tiny_store(tiny_demo_store):
    return tiny_demo_store


def _spec(store, run_dir, grouper, **over):
    # the store's own superpoints (about 100 with a feature), round 0 from the projected
    # features: no network is trained
    cfg = apply_overrides(get_preset("demo"), ["growing.grow=false", "grouper.n_groups=12"])
    return TrainSpec(cfg=cfg, store=str(store), names=NAMES, run_dir=str(run_dir),
                     grouper=grouper, distill=False, **over)


@pytest.mark.ray
@pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")
def test_pseudo_labels_on_ray_workers_agree_with_the_sparse_path(ray_local, tiny_store,
                                                                  tmp_path, monkeypatch):
    import logosp.grouping.superpoint_table as table
    from logosp.data.store import SceneStore
    from logosp.distributed import DistributedGFTGrouper

    store = tmp_path / "store"  # the distributed path writes its rows to the store
    shutil.copytree(tiny_store, store)
    sparse = _spec(store, tmp_path / "sparse", "sparse")
    make_pseudo_labels(sparse, 0)
    # Small chunks (about 40 rows each) so that several are grouped and both workers hold
    # rows; the S x D table must never be stacked in this process, nor put in Ray's object
    # store from it: the grouper gets the dask array of the store's shards.
    wired = with_grouping(_spec(store, tmp_path / "dist", "distributed"))
    # workers reserving no CPU: the 2-CPU head is shared with the other tests' tasks; kept
    # for the next fit in this process (the conftest ends them after the module)
    dist = dataclasses.replace(wired, grouping=functools.partial(
        wired.grouping, chunk_rows=40, num_cpus_per_worker=0, keep_workers=True))

    def no_stacking(blocks):
        raise AssertionError("the distributed path stacked the superpoint feature table")

    put, fitted_on, fit, rows = [], [], DistributedGFTGrouper.fit, set()
    key = dist.grouping.keywords["key"]

    def recording_put(value, *args, **kwargs):
        put.append(value)
        return real_put(value, *args, **kwargs)

    def recording_fit(self, shards, *args, **kwargs):
        fitted_on.append(shards)
        # the rows the scene tasks wrote, read before the grouping deletes them
        rows.update(r.tobytes() for n in NAMES for r in SceneStore(store).load_array(n, key))
        return fit(self, shards, *args, **kwargs)

    real_put = ray_local.put
    monkeypatch.setattr(table, "stack_superpoint_features", no_stacking)
    monkeypatch.setattr(ray_local, "put", recording_put)
    monkeypatch.setattr(DistributedGFTGrouper, "fit", recording_fit)
    info = make_pseudo_labels(dist, 0)
    monkeypatch.undo()
    assert len(rows) == info["n_superpoints"]
    assert not any(SceneStore(store).has_array(n, key) for n in NAMES)  # deleted after group
    (shards,) = fitted_on
    assert hasattr(shards, "__dask_graph__")  # computed by Ray tasks reading the shards
    assert shards.shape[0] == info["n_superpoints"]
    assert shards.numblocks[0] == info["grouping"]["n_objects"]
    assert not any(isinstance(v, np.ndarray) and v.ndim == 2 and v.dtype == np.float32
                   and any(r.tobytes() in rows for r in v) for v in put), \
        "a feature block was put in Ray's object store from this process"
    g = info["grouping"]
    assert g["method"] == "distributed" and g["n_objects"] >= 2
    assert len(g["worker_rows"]) == 2 and min(g["worker_rows"]) > 0
    assert sum(g["worker_rows"]) == info["n_superpoints"] >= 50
    ref_labels, ref_cent, ref_info = load_pseudo_labels(sparse.run_dir, 0)
    labels, cent, _ = load_pseudo_labels(dist.run_dir, 0)
    assert info["n_superpoints"] == ref_info["n_superpoints"]
    assert g["n_patterns"] == ref_info["grouping"]["n_patterns"]  # the sparse path's rule
    a = np.concatenate([ref_labels[n] for n in NAMES])
    b = np.concatenate([labels[n] for n in NAMES])
    np.testing.assert_array_equal(a < 0, b < 0)  # the same points have a superpoint class
    assert adjusted_rand_score(a[a >= 0], b[b >= 0]) >= 0.95
    assert cent.shape == ref_cent.shape
    np.testing.assert_allclose(np.linalg.norm(cent, axis=1), 1, atol=1e-5)

    # Without a store the blocks are put from this process, as before the store's shards:
    # the same chunks, the same labels.
    driver = _spec(store, tmp_path / "driver", "distributed",
                   grouping=functools.partial(DistributedSuperpointGrouping, chunk_rows=40,
                                              num_cpus_per_worker=0, keep_workers=True))
    assert make_pseudo_labels(driver, 0)["grouping"]["n_objects"] == g["n_objects"]
    driver_labels = load_pseudo_labels(driver.run_dir, 0)[0]
    np.testing.assert_array_equal(np.concatenate([driver_labels[n] for n in NAMES]), b)

    # As `logosp train` with Ray Train workers makes them: one Ray task, which starts the
    # grouping actors itself (on this 2-CPU cluster: its CPU is lent back while it waits).
    from logosp.distributed.train import make_pseudo_labels_on_ray

    in_task = dataclasses.replace(dist, run_dir=str(tmp_path / "task"),  # its process keeps
                                  grouping=functools.partial(dist.grouping, keep_workers=False))
    Path(in_task.run_dir).mkdir()
    assert make_pseudo_labels_on_ray(in_task, 0)["grouping"]["method"] == "distributed"
    task_labels = load_pseudo_labels(in_task.run_dir, 0)[0]
    np.testing.assert_array_equal(np.concatenate([task_labels[n] for n in NAMES]), b)


@pytest.mark.ray
def test_distributed_grouping_errors(ray_local):
    g = GrouperConfig(n_classes=3, n_groups=4)
    grouping = DistributedSuperpointGrouping("distributed", g)
    grouping.add(np.ones((0, 8), np.float32))  # a scene without featured superpoints
    with pytest.raises(InputError, match="no superpoint has a feature"):
        grouping.group()
    grouping.add(np.eye(8, dtype=np.float32)[:5])
    with pytest.raises(InputError, match="features: 4 columns, but the blocks before have 8"):
        grouping.add(np.eye(4, dtype=np.float32))


def test_distributed_settings_fail_before_any_work(tiny_store, tmp_path):
    # before Ray is involved: the grouping's settings, the spec's grouper
    DistributedSuperpointGrouping("distributed", GrouperConfig(max_graph_size=30000))
    with pytest.raises(ConfigError, match="n_groups=50 is larger than n_patterns=10"):
        DistributedSuperpointGrouping("distributed", GrouperConfig(n_patterns=10))
    with pytest.raises(ConfigError, match="chunk_rows: expected an int >= 1, got 0"):
        DistributedSuperpointGrouping("distributed", GrouperConfig(), chunk_rows=0)
    with pytest.raises(ConfigError, match="runs 'distributed', got 'sparse'"):
        DistributedSuperpointGrouping("sparse", GrouperConfig())
    with pytest.raises(ConfigError, match="store, names: give both"):
        DistributedSuperpointGrouping("distributed", GrouperConfig(), store=str(tiny_store))
    # training alone does not know 'distributed': the pipeline gives it the grouping
    bare = _spec(tiny_store, tmp_path / "r", "distributed")
    with pytest.raises(ConfigError, match=r"grouper: expected one of \('sparse', 'dense', "
                                          r"'kmeans'\) for the in-process grouping, got "
                                          r"'distributed'.*logosp.pipeline.train.fit"):
        check_spec(bare)
    wired = with_grouping(bare)
    assert wired.grouping.func is DistributedSuperpointGrouping
    kw = wired.grouping.keywords
    assert (kw["num_workers"], kw["store"], kw["names"]) == (2, str(tiny_store), NAMES)
    assert kw["key"].startswith("grouping_")  # one array per run folder
    assert kw["key"] != with_grouping(_spec(tiny_store, tmp_path / "r2", "distributed")
                                      ).grouping.keywords["key"]
    check_spec(wired)
    # the pseudo-label scenes: --workers' tasks in flight, or in this process for 0
    assert wired.scene_map.func is map_scene_tasks
    assert wired.scene_map.keywords == {"store": str(tiny_store), "num_workers": "auto"}
    assert with_grouping(bare, scene_workers=3).scene_map.keywords["num_workers"] == 3
    in_process = with_grouping(bare, scene_workers=0)
    assert in_process.scene_map is None and in_process.grouping.func is \
        DistributedSuperpointGrouping
    for bad in (-1, "all", True, 1.5):
        with pytest.raises(ConfigError, match=r"scene_workers: expected an int >= 0 or "
                                              r"'auto', got"):
            with_grouping(bare, scene_workers=bad)
    assert with_grouping(_spec(tiny_store, tmp_path / "r", "sparse")).grouping is None
    check_spec(dataclasses.replace(wired, cfg=apply_overrides(
        wired.cfg, ["grouper.max_graph_size=30000"])))
    with pytest.raises(ConfigError, match=r"got 'bogus'"):
        check_spec(_spec(tiny_store, tmp_path / "r", "bogus"))


def test_in_process_grouping_of_blocks_is_the_grouping_of_the_table():
    X, _ = make_unit_mixture(240, 16, 3, noise=0.2, random_state=0)
    g = GrouperConfig(n_classes=3, n_groups=4, n_init=2)
    grouping = SuperpointGrouping("kmeans", g)
    for block in (X[:100], X[100:100], X[100:]):  # one block per scene, one of them empty
        grouping.add(block)
    assert grouping.n_rows == 240
    labels, cent, info = grouping.group()
    ref_labels, ref_cent, _ = group_superpoints("kmeans", X, g)
    np.testing.assert_array_equal(labels, ref_labels)
    np.testing.assert_array_equal(cent, ref_cent)
    with pytest.raises(InputError, match="no superpoint has a feature"):
        SuperpointGrouping("sparse", g).group()


def test_dataset_job_and_train_cli_take_grouper_distributed(tmp_path, capsys):
    from logosp.cli.run import build_parser
    from logosp.cli.train import load_train_file
    from logosp.data.store import SceneStore
    from logosp.pipeline.job import JobSpec, plan_job

    assert GROUPERS == ("sparse", "dense", "kmeans", "distributed", "auto")
    ap = build_parser("scannet")
    args = ap.parse_args(["--root", "r", "--out", "o", "--grouper", "distributed",
                          "--grouper-workers", "3"])
    assert (args.grouper, args.grouper_workers) == ("distributed", 3)
    with pytest.raises(SystemExit) as exc:
        ap.parse_args(["--root", "r", "--out", "o", "--grouper", "spectral"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--grouper: invalid choice: 'spectral'" in err
    assert "'sparse', 'dense', 'kmeans', 'distributed', 'auto'" in err
    assert "distributed (the sparse path on Ray actors)" in " ".join(ap.format_help().split())
    with pytest.raises(ConfigError, match=r"grouper: expected one of \('sparse', 'dense', "
                                          r"'kmeans', 'distributed', 'auto'\), got "
                                          r"'spectral'"):
        plan_job(JobSpec("scannet", str(tmp_path / "out"), root=str(tmp_path),
                         grouper="spectral"))

    with pytest.raises(ConfigError, match="grouper_workers: expected an int >= 1, got 0"):
        plan_job(JobSpec("scannet", str(tmp_path / "out"), root=str(tmp_path),
                         grouper="distributed", grouper_workers=0))

    store = SceneStore(tmp_path / "store")

    def train_file(extra):
        cfg_file = tmp_path / "train.yaml"
        cfg_file.write_text(f"preset: demo\nrun:\n  store: {store.path}\n  out: "
                            f"{tmp_path / 'run'}\n" + "".join(f"  {line}\n" for line in extra))
        return cfg_file

    spec, _ = load_train_file(train_file(["grouper: distributed"]))
    assert spec.grouper == "distributed"
    assert spec.grouping.func is DistributedSuperpointGrouping
    assert spec.grouping.keywords["num_workers"] == 2
    assert spec.grouping.keywords["store"] == str(store.path)
    spec, _ = load_train_file(train_file(["grouper: distributed", "grouper_workers: 3"]))
    assert spec.grouping.func is DistributedSuperpointGrouping
    assert spec.grouping.keywords["num_workers"] == 3
    assert load_train_file(train_file(["grouper: dense"]))[0].grouping is None
    with pytest.raises(ConfigError, match=r"run.grouper must be one of sparse, dense, "
                                          r"kmeans, distributed, auto, got 'spectral'"):
        load_train_file(train_file(["grouper: spectral"]))
    # logosp train has no job plan to choose in: auto is refused, one line, before any work
    with pytest.raises(ConfigError, match=r"grouper: 'auto' is chosen by the job before "
                                          r"training"):
        load_train_file(train_file(["grouper: auto"]))
    with pytest.raises(ConfigError, match=r"run.grouper_workers must be an int >= 1, got 0"):
        load_train_file(train_file(["grouper: distributed", "grouper_workers: 0"]))
    assert load_train_file(train_file([]))[1]["cpus_per_worker"] == 1.0
    assert load_train_file(train_file(["cpus_per_worker: 4"]))[1]["cpus_per_worker"] == 4.0
    with pytest.raises(ConfigError, match=r"run.cpus_per_worker must be a number >= 1, got 0"):
        load_train_file(train_file(["cpus_per_worker: 0"]))
