"""The pseudo-label step's per-scene work on Ray tasks (``TrainSpec.scene_map``, which
``with_grouping`` gives the distributed grouping), and the store arrays it leaves: none."""

from __future__ import annotations

import dataclasses
import functools
import shutil
import uuid

import numpy as np
import pytest

from logosp.config import apply_overrides, get_preset
from logosp.data import Scene
from logosp.data.store import SceneStore
from logosp.distributed import DistributedSuperpointGrouping
from logosp.exceptions import InputError, LogospError
from logosp.models.checkpoint import save_checkpoint
from logosp.pipeline.train import with_grouping
from logosp.training import pseudo_labels
from logosp.training.spec import TrainSpec, build_model, training_hash

# not the store's order: the rows must follow the spec's names, whatever order tasks end in
NAMES = ("room_0002", "room_0000", "room_0001")


def _check_delete_array(store: SceneStore) -> None:
    store.write(Scene("s0", np.zeros((4, 3)), np.zeros((4, 3), np.uint8)))
    store.write_array("s0", "grouping_abc", np.ones((4, 2), np.float32), meta={"rows": 4})
    store.write_array("s0", "superpoints", np.arange(4))
    store.delete_array("s0", "grouping_abc")
    assert not store.has_array("s0", "grouping_abc")
    # the scene and its other arrays are untouched
    assert store.has("s0") and store.load("s0").n_points == 4
    np.testing.assert_array_equal(store.load_array("s0", "superpoints"), np.arange(4))
    store.delete_array("s0", "grouping_abc")  # gone already: no error
    store.delete_array("no_such_scene", "grouping_abc")  # no scene: no error
    with pytest.raises(InputError, match=r"array key: 'points' must be an identifier and not "
                                         r"one of \['frames', 'points', 'scene'\]"):
        store.delete_array("s0", "points")
    assert store.load("s0").n_points == 4


def test_delete_array_on_a_local_store(tmp_path):
    _check_delete_array(SceneStore(tmp_path / "store"))


def test_delete_array_on_an_object_store(s3_server):
    store = SceneStore(f"s3://{s3_server['bucket']}/t-{uuid.uuid4().hex[:8]}")
    assert type(store).__name__ == "ObjectSceneStore"
    _check_delete_array(store)


def _spec(store, run_dir) -> TrainSpec:
    # the network (narrow widths) from a checkpoint, superpoints grown: every step of a
    # round after distillation
    cfg = apply_overrides(get_preset("demo"), ["growing.m_first=30", "growing.m_last=25",
                                               "grouper.n_groups=12"])
    return TrainSpec(cfg=cfg, store=str(store), names=NAMES, run_dir=str(run_dir),
                     grouper="distributed", model_planes=(8, 16, 16, 16))


def _with_checkpoint(spec: TrainSpec) -> TrainSpec:
    model = build_model(spec, seed=5)  # not the initialisation: the checkpoint is read
    save_checkpoint(spec.run_dir, {"phase": "distill", "round": -1, "epoch": 1,
                                   "config_hash": training_hash(spec),
                                   "model": model.state_dict()})
    return spec


@pytest.mark.ray
@pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")
def test_scene_tasks_give_the_in_process_rows_and_labels(ray_local, tiny_demo_store,
                                                          tmp_path, monkeypatch):
    store = tmp_path / "store"  # the grouping writes its rows into it
    shutil.copytree(tiny_demo_store, store)
    calls = []
    features = pseudo_labels.point_features

    def counted(*args, **kwargs):
        calls.append(1)
        return features(*args, **kwargs)

    monkeypatch.setattr(pseudo_labels, "point_features", counted)
    blocks = {}
    delete = DistributedSuperpointGrouping._delete_blocks

    def kept_then_deleted(self):
        s = SceneStore(store)
        blocks[self.key] = {n: s.load_array(n, self.key) for n in NAMES}
        delete(self)

    monkeypatch.setattr(DistributedSuperpointGrouping, "_delete_blocks", kept_then_deleted)

    def wired(run_dir, **over):
        spec = with_grouping(_with_checkpoint(_spec(store, run_dir)))
        # small chunks: several of them; actors of no CPU kept for the second fit (the
        # 2-CPU head is shared with the scene tasks)
        return dataclasses.replace(spec, grouping=functools.partial(
            spec.grouping, chunk_rows=40, num_cpus_per_worker=0, keep_workers=True), **over)

    here = wired(tmp_path / "here", scene_map=None)  # today's path: the scenes in process
    (tmp_path / "here").mkdir(exist_ok=True)
    info_here = pseudo_labels.make_pseudo_labels(here, 0)
    assert len(calls) == len(NAMES)
    tasks = wired(tmp_path / "tasks")
    assert tasks.scene_map is not None
    lines = []
    tasks = dataclasses.replace(tasks, scene_map=functools.partial(tasks.scene_map,
                                                                   log=lines.append))
    info_tasks = pseudo_labels.make_pseudo_labels(tasks, 0)
    assert len(calls) == len(NAMES)  # this process ran no network: the tasks did
    assert lines == [lines[0]] and lines[0].startswith("pseudo-labels r0: 3 scenes: 3 done, "
                                                        "0 failed (")

    key_here, key_tasks = here.grouping.keywords["key"], tasks.grouping.keywords["key"]
    assert key_here != key_tasks  # one key per run folder
    for n in NAMES:  # the same pooled rows, bit for bit, in the spec's order of scenes
        a, b = blocks[key_here][n], blocks[key_tasks][n]
        assert a.dtype == b.dtype == np.float32 and a.shape == b.shape and a.shape[0] > 0
        assert a.tobytes() == b.tobytes()
    assert info_tasks["n_superpoints"] == info_here["n_superpoints"] >= 60
    assert info_tasks["grouping"]["n_objects"] == info_here["grouping"]["n_objects"] >= 2
    ref, ref_cent, _ = pseudo_labels.load_pseudo_labels(here.run_dir, 0)
    got, cent, _ = pseudo_labels.load_pseudo_labels(tasks.run_dir, 0)
    assert list(got) == list(NAMES)
    for n in NAMES:
        np.testing.assert_array_equal(got[n], ref[n])
    np.testing.assert_array_equal(cent, ref_cent)
    # a finished round leaves no per-run array in the store
    left = {a for s in SceneStore(store).manifest()["scenes"].values() for a in s["arrays"]}
    assert not {a for a in left if a.startswith("grouping_")}, left
    assert "superpoints" in left


def test_a_failed_scene_stops_the_round_naming_the_scene(tiny_demo_store, tmp_path,
                                                        monkeypatch):
    import logosp.distributed.pseudo_labels as tasks
    from logosp.distributed.scenes import map_scenes

    store = tmp_path / "store"
    shutil.copytree(tiny_demo_store, store)
    SceneStore(store).delete_array("room_0000", "superpoints")  # that scene cannot grow
    spec = with_grouping(_with_checkpoint(_spec(store, tmp_path / "run")))
    # the scenes computed here: map_scenes reports an item's exception by the same _call
    # with Ray or without
    monkeypatch.setattr(tasks, "map_scenes", functools.partial(map_scenes, use_ray=False))
    lines = []
    spec = dataclasses.replace(spec, scene_map=functools.partial(spec.scene_map,
                                                                 log=lines.append))
    with pytest.raises(LogospError, match=r"pseudo-labels r0: 1 of 3 scene\(s\) failed "
                                          r"\(room_0000: CorruptFileError: .*no array "
                                          r"'superpoints' for scene 'room_0000'\); every "
                                          r"training scene's superpoints are grouped"):
        pseudo_labels.make_pseudo_labels(spec, 0)
    assert lines[0].startswith("pseudo-labels r0: 3 scenes: 2 done, 1 failed (")
    # nothing of the round was kept: no labels, and the two blocks written are deleted by
    # the next finished round of this run (the same key)
    assert not pseudo_labels.pseudo_label_path(spec.run_dir, 0).exists()
