"""`logosp evaluate` / `logosp predict` and the inference functions behind them."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from logosp.cli import main
from logosp.config import config_to_dict, get_preset
from logosp.data.classes import DEMO_CLASSES
from logosp.data.store import SceneStore
from logosp.data.synthetic import make_room
from logosp.evaluation import (
    centroids_from_features,
    evaluate_store,
    load_trained,
    predict_labels,
    segmentation_metrics,
    superpoint_features,
)
from logosp.exceptions import CorruptFileError, InputError, LogospError
from logosp.models.checkpoint import save_checkpoint
from logosp.models.network import make_network
from logosp.training.segment import point_features

PLANES = (8, 16, 16, 16)
N_CLASSES = len(DEMO_CLASSES)


def _grid_superpoints(xyz: np.ndarray, cell: float = 0.8) -> np.ndarray:
    """Fake superpoints: cells of a coarse grid, contiguous ids."""
    key = np.floor((xyz - xyz.min(0)) / cell).astype(np.int64)
    _, ids = np.unique(key, axis=0, return_inverse=True)
    return ids.reshape(-1).astype(np.int64)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    st = SceneStore(tmp_path_factory.mktemp("store") / "demo")
    st.set_attrs(dataset="demo", class_names=list(DEMO_CLASSES))
    for i in range(2):
        scene = make_room(10 + i, n_points=3000, n_frames=2, image_size=(24, 32),
                          name=f"room_{i}")
        st.write(scene)
        st.write_array(scene.name, "superpoints", _grid_superpoints(scene.xyz))
    return st


def _state(phase="segment", seed=0):
    cfg = get_preset("demo")
    model = make_network(PLANES, seed)
    rng = np.random.default_rng(seed)
    c = rng.standard_normal((N_CLASSES, 384)).astype(np.float32)
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    return {
        "phase": phase, "round": 0 if phase == "segment" else -1, "epoch": 3,
        "config_hash": "test", "model": model.state_dict(),
        "centroids": c if phase == "segment" else None, "pseudo_version": 0,
        "history": [], "config": config_to_dict(cfg), "model_planes": list(PLANES),
        "grouper": "sparse", "class_names": list(DEMO_CLASSES),
    }, model, c, cfg


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    state, model, c, cfg = _state()
    return save_checkpoint(run, state), model, c, cfg


def test_load_trained_rebuilds_model_and_centroids(checkpoint, store):
    path, model, c, cfg = checkpoint
    m2, c2, cfg2, names = load_trained(path)
    assert not m2.training
    assert names == list(DEMO_CLASSES)
    assert cfg2.network.voxel_size == cfg.network.voxel_size and cfg2.preset == cfg.preset
    np.testing.assert_allclose(c2, c, atol=1e-6)
    s = store.load("room_0", frames=False)
    f1 = point_features(model, s.xyz, s.rgb, voxel_size=cfg.network.voxel_size)
    f2 = point_features(m2, s.xyz, s.rgb, voxel_size=cfg.network.voxel_size)
    np.testing.assert_allclose(f1, f2, atol=1e-5)


def test_evaluate_cli_writes_metrics_and_confusion(checkpoint, store, tmp_path, capsys):
    path, model, c, cfg = checkpoint
    out = tmp_path / "eval"
    rc = main(["evaluate", str(path), "--store", str(store.path), "--out", str(out),
               "--device", "cpu"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "mIoU" in printed and "wall" in printed
    m = json.loads((out / "metrics.json").read_text())
    for k in ("OA", "mAcc", "mIoU"):
        assert 0.0 <= m[k] <= 1.0
    assert m["n_scenes"] == 2 and m["n_skipped"] == 0 and m["phase"] == "segment"
    assert set(m["per_class_iou"]) == set(DEMO_CLASSES)
    # Same numbers as a direct computation over both scenes.
    preds, gts = [], []
    for n in ("room_0", "room_1"):
        s = store.load(n, frames=False)
        f = point_features(model, s.xyz, s.rgb, voxel_size=cfg.network.voxel_size)
        preds.append(np.argmax(f @ c.T, axis=1))
        gts.append(s.labels)
    ref = segmentation_metrics(np.concatenate(preds), np.concatenate(gts), N_CLASSES)
    assert m["OA"] == pytest.approx(ref["OA"]) and m["mIoU"] == pytest.approx(ref["mIoU"])
    assert m["n_points"] == ref["n_points"]
    assert np.asarray(m["confusion"]).sum() <= m["n_points"]
    png = out / "confusion.png"
    assert png.stat().st_size > 0
    with Image.open(png) as im:
        im.verify()
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] > 100


def test_evaluate_cli_subset_and_default_out(checkpoint, store, tmp_path):
    path, *_ = checkpoint
    split = tmp_path / "val.txt"
    split.write_text("# validation\nroom_1\n\n")
    before = set(path.parent.glob("eval-*"))
    rc = main(["evaluate", str(path), "--store", str(store.path), "--split", str(split)])
    assert rc == 0
    (new,) = set(path.parent.glob("eval-*")) - before  # default: a new folder beside it
    m = json.loads((new / "metrics.json").read_text())
    assert m["n_scenes"] == 1 and list(m["per_scene"]) == ["room_1"]
    assert (new / "confusion.png").stat().st_size > 0
    assert not (path.parent / "metrics.json").exists()
    rc = main(["evaluate", str(path), "--store", str(store.path), "--scenes", "room_0,nope",
               "--out", str(tmp_path / "x")])
    assert rc == 2
    # One way to write a list: comma-separated, blanks and repeats dropped.
    rc = main(["evaluate", str(path), "--store", str(store.path), "--scenes",
               " room_1, room_1,", "--out", str(tmp_path / "y")])
    assert rc == 0
    assert list(json.loads((tmp_path / "y/metrics.json").read_text())["per_scene"]) == ["room_1"]
    with pytest.raises(SystemExit) as e:  # no name at all: a usage error
        main(["evaluate", str(path), "--store", str(store.path), "--scenes", ",", "--out",
              str(tmp_path / "z")])
    assert e.value.code == 2


def _logosp(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "logosp", *map(str, args)],
                          capture_output=True, text=True, check=False,
                          cwd=cwd or Path(__file__).resolve().parents[1])


def test_evaluate_without_out_never_overwrites(checkpoint, store, tmp_path):
    """As a user runs it: twice without --out beside a run that has its own metrics.json."""
    path, *_ = checkpoint
    run = tmp_path / "run"
    run.mkdir()
    ck = Path(shutil.copy(path, run / "checkpoint.pt"))
    (run / "metrics.json").write_text('{"the run": "its own metrics"}')
    (run / "eval-taken").mkdir()
    dirs = []
    for _ in range(2):
        r = _logosp("evaluate", ck, "--store", store.path, "--scenes", "room_0",
                    "--device", "cpu")
        assert r.returncode == 0, r.stderr
        new = sorted(set(run.glob("eval-*")) - {run / "eval-taken"} - set(dirs))
        assert len(new) == 1, new
        dirs.append(new[0])
        assert str(new[0] / "metrics.json") in r.stdout
        assert json.loads((new[0] / "metrics.json").read_text())["n_scenes"] == 1
        assert (new[0] / "confusion.png").stat().st_size > 0
    assert dirs[0] != dirs[1]  # the same second gives eval-<time>-2, never the same folder
    assert json.loads((run / "metrics.json").read_text()) == {"the run": "its own metrics"}
    assert not any((run / "eval-taken").iterdir())
    # A failed evaluation leaves no empty folder behind.
    r = _logosp("evaluate", ck, "--store", store.path, "--scenes", "nope")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert len(list(run.glob("eval-*"))) == 3


def test_new_eval_dir_counts_up_within_a_second(tmp_path):
    from logosp.cli.evaluate import new_eval_dir

    ck = tmp_path / "checkpoint.pt"
    made = [new_eval_dir(ck, now=0.0) for _ in range(3)]
    stamp = made[0].name[len("eval-"):]
    assert [p.name for p in made] == [f"eval-{stamp}", f"eval-{stamp}-2", f"eval-{stamp}-3"]
    assert all(p.is_dir() and p.parent == tmp_path for p in made)


def test_predict_cli_labels_ply_and_store(checkpoint, store, tmp_path, capsys):
    from plyfile import PlyData

    path, model, c, cfg = checkpoint
    out = tmp_path / "pred"
    # In this process whatever $RAY_ADDRESS says (the default follows it): the same command
    # on Ray tasks, its PLYs included, is tests/test_predict.py's.
    args = ["predict", str(path), "--store", str(store.path), "--out", str(out), "--workers", "0"]
    rc = main(args)
    assert rc == 0
    assert "2 predicted" in capsys.readouterr().out
    for n in ("room_0", "room_1"):
        s = store.load(n, frames=False)
        labels = np.load(out / f"{n}.npy")
        f = point_features(model, s.xyz, s.rgb, voxel_size=cfg.network.voxel_size)
        np.testing.assert_array_equal(labels, np.argmax(f @ c.T, axis=1))
        np.testing.assert_array_equal(
            labels, predict_labels(model, s.xyz, s.rgb, c, voxel_size=cfg.network.voxel_size))
        np.testing.assert_array_equal(store.load_array(n, "prediction"), labels)
        assert store.array_meta(n, "prediction")["checkpoint"]
        ply = PlyData.read(str(out / f"{n}.ply"))
        assert ply["vertex"].count == s.n_points
        np.testing.assert_array_equal(ply["vertex"]["label"], labels)
    # A rerun with the same checkpoint resumes: nothing recomputed.
    rc = main(args)
    assert rc == 0 and "0 predicted, 2 already done" in capsys.readouterr().out


def test_distill_checkpoint_gives_clear_error(store, tmp_path, capsys):
    state, *_ = _state(phase="distill")
    path = save_checkpoint(tmp_path, state)
    with pytest.raises(LogospError, match="distillation checkpoint"):
        load_trained(path)
    rc = main(["evaluate", str(path), "--store", str(store.path), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "has no class centroids: it is a distillation checkpoint" in err
    assert len(err.strip().splitlines()) == 1


def test_missing_and_corrupt_checkpoint_named(store, tmp_path, capsys):
    missing = tmp_path / "nope" / "checkpoint.pt"
    with pytest.raises(CorruptFileError, match="nope"):
        load_trained(missing)
    rc = main(["predict", str(missing), "--store", str(store.path), "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and str(missing) in err and "not found" in err
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CorruptFileError, match="bad.pt"):
        load_trained(bad)
    state, *_ = _state()
    state["model_planes"] = [8, 16, 16, 32]  # weights of another width
    with pytest.raises(CorruptFileError, match="do not fit"):
        load_trained(save_checkpoint(tmp_path / "w", state))


def test_cross_dataset_centroids_from_features(checkpoint, store, tmp_path):
    _, model, _, cfg = checkpoint
    sp = superpoint_features(model, store, None, cfg=cfg, grow_to=None, show_progress=False)
    n_sp = sum(int(store.load_array(n, "superpoints").max()) + 1 for n in store.names())
    assert sp["features"].shape == (n_sp, 384)
    np.testing.assert_allclose(np.linalg.norm(sp["features"], axis=1), 1.0, atol=1e-5)
    assert sp["n_superpoint_scenes"] == 2 and sp["labels"].max() < N_CLASSES
    grown = superpoint_features(model, store, ["room_0"], cfg=cfg, grow_to=5, show_progress=False)
    assert grown["features"].shape[0] <= 5
    cents = centroids_from_features(model, store, None, 4, 0, cfg=cfg, grow_to=None,
                                    show_progress=False)
    assert cents.shape == (4, 384)
    np.testing.assert_allclose(np.linalg.norm(cents, axis=1), 1.0, atol=1e-5)
    again = centroids_from_features(model, store, None, 4, 0, cfg=cfg, grow_to=None,
                                    show_progress=False)
    np.testing.assert_array_equal(cents, again)
    m = evaluate_store(model, cents, store, cfg=cfg, class_names=DEMO_CLASSES,
                       show_progress=False)
    assert m["n_clusters"] == 4 and 0.0 <= m["mIoU"] <= 1.0
    with pytest.raises(InputError, match="centroids"):
        centroids_from_features(model, store, ["room_0"], 10_000, 0, cfg=cfg, grow_to=None,
                                show_progress=False)
    # The CLI path: a distillation checkpoint is fine once centroids come from features.
    state, *_ = _state(phase="distill")
    dpath = save_checkpoint(tmp_path / "d", state)
    out = tmp_path / "cross"
    rc = main(["evaluate", str(dpath), "--store", str(store.path), "--centroids-from",
               str(store.path), "--grow-to", "0", "--out", str(out)])
    assert rc == 0
    rep = json.loads((out / "metrics.json").read_text())
    assert rep["centroids"]["source"] == "kmeans" and rep["n_clusters"] == N_CLASSES


def test_point_sample_path_without_superpoints(checkpoint, tmp_path):
    _, model, _, cfg = checkpoint
    st = SceneStore(tmp_path / "bare")
    st.write(make_room(3, n_points=1500, n_frames=0, name="r"))
    sp = superpoint_features(model, st, None, cfg=cfg, points_per_scene=400,
                             show_progress=False)
    assert sp["features"].shape == (400, 384) and sp["n_point_scenes"] == 1


def test_unlabelled_scenes_skipped_and_counted(checkpoint, tmp_path):
    from logosp.data.scene import Scene

    _, model, c, cfg = checkpoint
    st = SceneStore(tmp_path / "mixed")
    st.write(make_room(4, n_points=1500, n_frames=0, name="a"))
    s = make_room(5, n_points=1500, n_frames=0, name="b")
    st.write(Scene("b", s.xyz, s.rgb))
    m = evaluate_store(model, c, st, cfg=cfg, class_names=DEMO_CLASSES, show_progress=False)
    assert m["n_scenes"] == 1 and m["n_skipped"] == 1 and m["skipped"] == ["b"]
    with pytest.raises(InputError, match="none of the 1 scenes has labels"):
        evaluate_store(model, c, st, ["b"], cfg=cfg, class_names=DEMO_CLASSES,
                       show_progress=False)


def test_evaluate_patterns_plot(checkpoint, store, tmp_path):
    path, *_ = checkpoint
    out = tmp_path / "pat"
    rc = main(["evaluate", str(path), "--store", str(store.path), "--out", str(out),
               "--patterns", "--patterns-grouper", "dense", "--grow-to", "0"])
    assert rc == 0
    rep = json.loads((out / "metrics.json").read_text())
    n_sp = sum(int(store.load_array(n, "superpoints").max()) + 1 for n in store.names())
    assert rep["patterns"]["n_superpoints"] == n_sp
    assert rep["patterns"]["signatures"] == "true classes"
    assert rep["patterns"]["grouper"] == "dense" and rep["patterns"]["n_patterns"] >= 1
    with Image.open(out / "patterns.png") as im:
        assert im.format == "PNG" and im.size[0] > 300
