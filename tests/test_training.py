"""The training plan: phases, resume, bad configuration. Small rooms, tiny network."""

import numpy as np
import pytest
import torch

from logosp.config import apply_overrides, get_preset
from logosp.data.store import SceneStore
from logosp.distributed.train import fit
from logosp.exceptions import ConfigError, InputError
from logosp.pipeline.demo import run_demo
from logosp.models.checkpoint import load_checkpoint
from logosp.training import TrainSpec, check_spec, load_pseudo_labels, plan
from logosp.training.phase import shard_names

TINY = dict(n_scenes=3, n_val=1, n_points=5000, n_frames=4, image_size=(60, 80),
            verbose=False)
PLANES = (8, 8, 16, 16)


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    run_demo(out, train=False, **TINY)
    return out / "store"


def _spec(store, run_dir, **over):
    cfg = apply_overrides(get_preset("demo"), [
        "distill.epochs=2", "distill.batch_size=2", "segment.batch_size=2",
        "growing.rounds=2", "growing.epochs_per_round=1", "segment.epochs=2",
        "growing.m_first=12",
        "growing.m_last=8", "grouper.n_groups=12"] + over.pop("overrides", []))
    kw = dict(cfg=cfg, store=str(store), names=("room_0000", "room_0001", "room_0002"),
              run_dir=str(run_dir), grouper="sparse", model_planes=PLANES)
    kw.update(over)
    return TrainSpec(**kw)


def test_segmentation_augmentation_follows_the_config(tmp_path):
    from logosp.training.augment import ELASTIC_INDOOR
    from logosp.training.phase import phase_augmentation as _augmentation

    plain = _spec(tmp_path, tmp_path)
    assert _augmentation(plain, "segment") == _augmentation(plain, "distill")
    assert _augmentation(plain, "segment").flip_p == 0 and _augmentation(plain, "segment").elastic == ()
    both = _spec(tmp_path, tmp_path, overrides=["segment.flip_p=0.5", "segment.elastic=true"])
    aug = _augmentation(both, "segment")
    assert aug.flip_p == 0.5 and aug.elastic == ELASTIC_INDOOR
    # Distillation keeps the authors' distillation augmentation whatever segmentation uses.
    assert _augmentation(both, "distill") == _augmentation(plain, "distill")


def test_round_schedule():
    from logosp.training.schedule import round_schedule

    paper = get_preset("scannet-paper")
    rs = round_schedule(paper)
    assert len(rs) == 20 and [m for m, _ in rs[:6]] == [80, 70, 60, 50, 40, 40]
    assert sum(e for _, e in rs) == 200
    assert round_schedule(get_preset("scannet-authors_code")) == [(40, 200)]
    odd = apply_overrides(paper, ["segment.epochs=25"])
    assert [e for _, e in round_schedule(odd)] == [10, 10, 5]
    # hold_last_round: the T-th refresh is the last; its round takes the remaining epochs.
    held = apply_overrides(paper, ["growing.hold_last_round=true"])
    assert round_schedule(held) == [(80, 10), (70, 10), (60, 10), (50, 10), (40, 160)]
    demo = apply_overrides(get_preset("demo-paper"), ["growing.epochs_per_round=10",
                                                      "growing.hold_last_round=true"])
    assert round_schedule(demo) == [(40, 10), (30, 10), (20, 19)]
    # Fewer epochs than T rounds: nothing to hold, the plain schedule.
    short = apply_overrides(held, ["segment.epochs=25"])
    assert round_schedule(short) == round_schedule(odd)


def test_plan_and_shard():
    spec = _spec("x", "y")
    assert plan(spec) == [("distill", -1), ("segment", 0), ("segment", 1)]
    assert plan(_spec("x", "y", distill=False)) == [("segment", 0), ("segment", 1)]
    shards = [shard_names(list("abcde"), r, 2) for r in range(2)]
    assert [len(s) for s in shards] == [3, 3]
    assert set(shards[0]) | set(shards[1]) == set("abcde")


def _tensorboard_scalars(run_dir) -> dict:
    """``{event file name: [(step, tag), ...]}`` of a run's TensorBoard folder (the files
    are TFRecords of Event protos: length, its CRC, the proto, its CRC)."""
    import struct

    from tensorboardX.proto.event_pb2 import Event

    out = {}
    for path in sorted((run_dir / "tensorboard").glob("events.out.tfevents.*")):
        data, i, rows = path.read_bytes(), 0, []
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            ev = Event.FromString(data[i + 12:i + 12 + n])
            rows += [(ev.step, v.tag) for v in ev.summary.value]
            i += 12 + n + 4
        out[path.name] = rows
    return out


def test_tensorboard_log_one_writer_lazily(tmp_path):
    from logosp.training.logs import TensorBoardLog

    rec = {"phase": "segment", "round": 0, "loss": 1.0, "lr": 0.1, "seconds": 2.0}
    with TensorBoardLog(tmp_path) as tb:
        assert not (tmp_path / "tensorboard").exists()  # nothing logged: no file
        for step in (1, 2, 3):
            tb.add(rec, step)
    tb.close()  # closing twice is harmless
    (rows,) = _tensorboard_scalars(tmp_path).values()
    assert sorted({s for s, _ in rows}) == [1, 2, 3]
    assert {t for _, t in rows} == {"segment/loss", "segment/lr", "segment/epoch_seconds",
                                    "segment/round"}
    # Closed on an error too, with what was added before it on disk.
    with pytest.raises(RuntimeError), TensorBoardLog(tmp_path / "e") as tb:
        tb.add({**rec, "phase": "distill"}, 1)
        raise RuntimeError
    assert tb._writer is None
    assert (1, "distill/loss") in next(iter(_tensorboard_scalars(tmp_path / "e").values()))


def test_run_phase_alone_has_its_own_writer(tiny_store, tmp_path):
    # As a Ray Train phase runs it (no run-wide writer passed): one file for the phase,
    # closed when the phase ends.
    from logosp.training.phase import run_phase

    spec = _spec(tiny_store, tmp_path / "r")
    (tmp_path / "r").mkdir()
    run_phase(spec, "distill", -1, show_progress=False)
    (rows,) = _tensorboard_scalars(tmp_path / "r").values()
    assert sorted({s for s, t in rows if t == "distill/loss"}) == [1, 2]


def test_fit_then_resume_is_identical(tiny_store, tmp_path):
    # The paper's fixed centroids here; the trained classifier has its own test below.
    fixed = ["segment.train_centroids=false"]
    full = _spec(tiny_store, tmp_path / "full", overrides=fixed)
    summary = fit(full, log=lambda *a: None, show_progress=False)
    assert len(summary["pseudo_labels"]) == 2
    m = summary["pseudo_labels"][-1]["metrics"]
    assert 0 < m["mIoU"] <= 1 and 0 < m["OA"] <= 1
    ref = load_checkpoint(tmp_path / "full/checkpoint.pt")
    assert (ref["phase"], ref["round"], ref["epoch"]) == ("segment", 1, 1)
    # The paper: the last round's grouping centroids are the classifier, unchanged.
    np.testing.assert_array_equal(ref["centroids"], load_pseudo_labels(tmp_path / "full", 1)[1])
    assert ref["centroid_weights"] is None
    hist = (tmp_path / "full/history.csv").read_text().splitlines()
    assert hist[0].startswith("phase,round,epoch,loss") and len(hist) == 1 + 4
    # One writer for the whole run (one event file), every epoch of every phase in it.
    (rows,) = _tensorboard_scalars(tmp_path / "full").values()
    assert sorted({s for s, t in rows if t.endswith("/loss")}) == [1, 2, 3, 4]

    # Interrupt the second run after its first distillation epoch, then resume.
    part = _spec(tiny_store, tmp_path / "part", overrides=fixed)

    class Stop(Exception):
        pass

    import logosp.training.phase as method  # the module that saves checkpoints

    real = method.save_checkpoint

    def save_then_stop(run_dir, state):
        real(run_dir, state)
        if state["phase"] == "distill" and state["epoch"] == 1:
            raise Stop

    method.save_checkpoint = save_then_stop
    try:
        with pytest.raises(Stop):
            fit(part, log=lambda *a: None, show_progress=False)
    finally:
        method.save_checkpoint = real
    assert load_checkpoint(tmp_path / "part/checkpoint.pt")["epoch"] == 1
    with pytest.raises(ConfigError, match="--resume"):
        fit(part, log=lambda *a: None, show_progress=False)
    fit(part, resume=True, log=lambda *a: None, show_progress=False)
    got = load_checkpoint(tmp_path / "part/checkpoint.pt")
    for k, v in ref["model"].items():
        assert torch.equal(v, got["model"][k]), k
    np.testing.assert_array_equal(ref["centroids"], got["centroids"])
    # A finished run resumes to nothing.
    again = fit(part, resume=True, log=lambda *a: None, show_progress=False)
    assert again["seconds"] == {}
    # The interrupted run stopped in its first epoch's checkpoint, before logging it, and the
    # finished one logs nothing: the resumed run's writer (epochs 2-4) made the only file.
    (rows,) = _tensorboard_scalars(tmp_path / "part").values()
    assert sorted({s for s, t in rows if t.endswith("/loss")}) == [2, 3, 4]


def _stop_at(phase, r, epoch):
    """Patch ``save_checkpoint`` to raise after saving ``(phase, r, epoch)``; returns undo."""
    import logosp.training.phase as method  # the module that saves checkpoints

    class Stop(Exception):
        pass

    real = method.save_checkpoint

    def save_then_stop(run_dir, state):
        real(run_dir, state)
        if (state["phase"], state["round"], state["epoch"]) == (phase, r, epoch):
            raise Stop

    method.save_checkpoint = save_then_stop
    return Stop, lambda: setattr(method, "save_checkpoint", real)


def test_trained_centroids_switch_and_resume_mid_round(tiny_store, tmp_path):
    """``segment.train_centroids`` (the authors' code): the classifier starts at the round's
    centroids and moves; a run killed inside a round resumes to the same weights."""
    over = ["segment.train_centroids=true", "segment.epochs=4", "growing.epochs_per_round=2"]
    full = _spec(tiny_store, tmp_path / "full", overrides=over)
    fit(full, log=lambda *a: None, show_progress=False)
    ref = load_checkpoint(tmp_path / "full/checkpoint.pt")
    grouped = load_pseudo_labels(tmp_path / "full", 1)[1]
    grouped = grouped / np.linalg.norm(grouped, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(ref["centroids"], axis=1), 1.0, rtol=1e-5)
    assert np.abs(ref["centroids"] - grouped).max() > 1e-4
    assert ref["centroid_weights"].shape == ref["centroids"].shape

    part = _spec(tiny_store, tmp_path / "part", overrides=over)
    Stop, undo = _stop_at("segment", 1, 1)
    try:
        with pytest.raises(Stop):
            fit(part, log=lambda *a: None, show_progress=False)
    finally:
        undo()
    fit(part, resume=True, log=lambda *a: None, show_progress=False)
    got = load_checkpoint(tmp_path / "part/checkpoint.pt")
    assert torch.equal(ref["centroid_weights"], got["centroid_weights"])
    np.testing.assert_array_equal(ref["centroids"], got["centroids"])
    for k, v in ref["model"].items():
        assert torch.equal(v, got["model"][k]), k


def test_bad_configuration_fails_before_work(tiny_store, tmp_path):
    with pytest.raises(ConfigError, match="empty"):
        check_spec(_spec(tiny_store, tmp_path / "a", names=()))
    with pytest.raises(InputError, match="not in the store"):
        check_spec(_spec(tiny_store, tmp_path / "a", names=("room_0000", "ghost")))
    # A scene without features: the val room of the fixture was never projected.
    with pytest.raises(InputError, match="has no 'features'"):
        check_spec(_spec(tiny_store, tmp_path / "a", names=("room_0000", "room_0003")))
    with pytest.raises(ConfigError, match="12 evaluated classes"):
        check_spec(_spec(tiny_store, tmp_path / "a", overrides=["grouper.n_classes=13"]))
    # A checkpoint of another configuration is refused.
    run = tmp_path / "b"
    fit(_spec(tiny_store, run, overrides=["segment.epochs=1"]), log=lambda *a: None,
        show_progress=False)
    with pytest.raises(ConfigError, match="another configuration"):
        fit(_spec(tiny_store, run), resume=True, log=lambda *a: None, show_progress=False)
    assert not list(run.glob("pseudo_r1.npz"))


def test_store_is_untouched_by_training(tiny_store):
    store = SceneStore(tiny_store, create=False)
    assert store.has_array("room_0000", "features")
    assert not store.has_array("room_0000", "prediction")
