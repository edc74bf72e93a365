"""Predictions people can submit: ``matching.json``, the benchmark exports and the benchmarks'
own numbers on them (issue 31).

The nuScenes export is checked by the official nuscenes-devkit 1.2.0 (``validate_submission``
and ``LidarSegEval``), run in its own virtualenv (it pins numpy<2) on a v1.0-mini tree in the
published layout; SemanticKITTI and ScanNet by the benchmarks' rules reimplemented in
:mod:`logosp.evaluation.submission`, checked here on hand-computed cases.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import _layouts as layouts
import numpy as np
import pytest
from conftest import missing_infra

from logosp.data.classes import NUSCENES_CLASSES, SCANNET_CLASSES, SEMANTICKITTI_CLASSES
from logosp.evaluation.matching import Matching, complete_matching, load_matching
from logosp.evaluation.submission import (
    benchmark_split,
    export_split,
    fill_dropped,
    nuscenes_iou,
    reader_from_source,
    scannet_iou,
    semantickitti_iou,
)
from logosp.exceptions import InputError

REPO = Path(__file__).resolve().parents[1]
ENV = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
DEVKIT = "nuscenes-devkit==1.2.0"

#: Runs in the devkit's virtualenv: validate the submission, then evaluate it.
_DEVKIT_SCRIPT = """
import json, sys
from nuscenes import NuScenes
from nuscenes.eval.lidarseg.evaluate import LidarSegEval
from nuscenes.eval.lidarseg.validate_submission import validate_submission
root, results, eval_set = sys.argv[1:4]
nusc = NuScenes(version="v1.0-mini", dataroot=root, verbose=False)
validate_submission(nusc, results, eval_set, verbose=False)
r = LidarSegEval(nusc, results, eval_set, verbose=False).evaluate()
print(json.dumps({"miou": r["miou"], "iou": {k: None if v != v else float(v)
                                             for k, v in r["iou_per_class"].items()}}))
"""


@pytest.fixture(scope="session")
def devkit() -> Path:
    """The python of a virtualenv with the nuScenes devkit: ``$LOGOSP_DEVKIT_VENV`` or the
    repository's ``.venv-devkit`` (``.ci/run`` makes it), made here when missing."""
    venv = Path(os.environ.get("LOGOSP_DEVKIT_VENV", REPO / ".venv-devkit"))
    python = venv / "bin" / "python"
    ok = python.is_file() and subprocess.run(
        [str(python), "-c", "import nuscenes.eval.lidarseg.evaluate"],
        capture_output=True, check=False).returncode == 0
    if not ok:
        made = subprocess.run(f"{sys.executable} -m venv {venv} && {python} -m pip install -q "
                              f"'{DEVKIT}'", shell=True, capture_output=True, text=True,
                              check=False)
        if made.returncode != 0:
            missing_infra(f"no {DEVKIT} virtualenv at {venv} ({made.stderr.strip()[-300:]})",
                          f"python3 -m venv {venv} && {python} -m pip install '{DEVKIT}'")
    return python


@pytest.fixture(scope="session")
def nus_tree(shared_data, tmp_path_factory) -> Path:
    """v1.0-mini in the published layout (every table, lidarseg): three mini_train scenes
    and both mini_val scenes (the devkit evaluates every scene of the split)."""
    samples = layouts._nuscenes_samples(shared_data)
    extra = copy.deepcopy(samples[-1])
    extra.update(token="tok0916", scene="scene-0916", timestamp=extra["timestamp"] + 10,
                 lidar_name="tok0916__LIDAR_TOP.pcd.bin", points=extra["points"][::-1].copy())
    extra["lidarseg"] = layouts._synthetic_lidarseg(extra["points"])
    for ch, cam in extra["cams"].items():
        cam["name"] = f"tok0916__{ch}.jpg"
    from logosp.testing.layouts import write_nuscenes_raw

    root = tmp_path_factory.mktemp("nus_mini")
    write_nuscenes_raw(root, "v1.0-mini", samples + [extra])
    return root


@pytest.fixture(scope="session")
def nus_job(nus_tree, tmp_path_factory) -> Path:
    """``jobs/nuscenes.py`` on the tree, one epoch per phase: its OUT folder."""
    weights = layouts.random_vits14(tmp_path_factory.mktemp("w") / "dinov2_vits14.pth")
    out = tmp_path_factory.mktemp("nus_job") / "out"
    sets = ["distill.epochs=1", "segment.epochs=1", "growing.rounds=1",
            "growing.epochs_per_round=1", "projection.input_size=[56,84]", "growing.m_first=16",
            "growing.m_last=16", "grouper.n_groups=12", "superpoints.cluster_radius=1.0",
            "superpoints.min_points=3"]
    cmd = [sys.executable, str(REPO / "jobs" / "nuscenes.py"), "--root", str(nus_tree),
           "--out", str(out), "--workers", "0", "--train-workers", "0", "--weights",
           str(weights)] + [a for s in sets for a in ("--set", s)]
    res = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=600, check=False)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "submission: 2 scenes" in res.stdout, res.stdout[-2000:]
    return out


def _devkit_eval(devkit: Path, root: Path, results: Path, eval_set: str = "mini_val") -> dict:
    res = subprocess.run([str(devkit), "-c", _DEVKIT_SCRIPT, str(root), str(results), eval_set],
                         capture_output=True, text=True, timeout=300, check=False)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def _logosp(*args):
    return subprocess.run([sys.executable, "-m", "logosp", *map(str, args)], env=ENV,
                          capture_output=True, text=True, timeout=300, check=False)


# ------------------------------------------------------------------------------ nuScenes
def test_job_submission_is_accepted_and_scored_alike_by_the_nuscenes_devkit(nus_job, nus_tree,
                                                                             devkit):
    m = json.loads((nus_job / "metrics.json").read_text())
    b = m["benchmark"]
    assert b["format"] == "nuscenes" and b["folder"] == "submission" and b["n_scenes"] == 2
    sub = nus_job / "submission"
    meta = json.loads((sub / "mini_val" / "submission.json").read_text())["meta"]
    assert meta == {"use_camera": True, "use_lidar": True, "use_radar": False,
                    "use_map": False, "use_external": True}
    official = _devkit_eval(devkit, nus_tree, sub)
    assert abs(official["miou"] - b["mIoU"]) < 1e-6
    for name in NUSCENES_CLASSES:
        ours, theirs = b["per_class_iou"][name], official["iou"][name]
        assert (ours is None and theirs is None) or abs(ours - theirs) < 1e-6, name
    # Every point of each sweep, in its order, a challenge class 1..16.
    for f in (sub / "lidarseg" / "mini_val").iterdir():
        labels = np.fromfile(f, np.uint8)
        assert labels.size == 3000 and labels.min() >= 1 and labels.max() <= 16


def test_matching_json_names_what_it_was_computed_on_and_reproduces_the_metrics(nus_job):
    from logosp.data.store import SceneStore
    from logosp.evaluation import checkpoint_digest
    from logosp.evaluation.metrics import segmentation_metrics

    m = json.loads((nus_job / "metrics.json").read_text())
    mt = load_matching(nus_job / "matching.json")
    assert (nus_job / m["run"] / "matching.json").read_text() == \
        (nus_job / "matching.json").read_text()
    assert mt.split == "val" and sorted(mt.scenes) == ["tok0103", "tok0916"]
    assert mt.checkpoint == checkpoint_digest(nus_job / m["run"] / "checkpoint.pt")
    assert mt.class_names == NUSCENES_CLASSES and mt.n_clusters == 16
    assert mt.source["dataset"] == "nuscenes" and Path(mt.source["root"]).is_dir()
    store = SceneStore(nus_job / "store", create=False)
    pred = np.concatenate([store.load_array(n, "prediction") for n in mt.scenes])
    gt = np.concatenate([store.load(n, frames=False).labels for n in mt.scenes])
    hungarian = {k: c for k, (c, r) in enumerate(zip(mt.classes, mt.rules)) if r == "hungarian"}
    again = segmentation_metrics(pred, gt, 16, matching=hungarian)
    assert again["mIoU"] == pytest.approx(m["mIoU"], abs=1e-12)


def test_ground_truth_exported_scores_one_in_the_devkit(nus_job, nus_tree, devkit, tmp_path):
    """Class ids of the ground truth as predictions, one cluster per class: mIoU 1.0, by our
    benchmark block and by the devkit."""
    from logosp.data.store import SceneStore

    store = SceneStore(nus_job / "store", create=False)
    mt = load_matching(nus_job / "matching.json")
    bench_reader = reader_from_source(mt.source, benchmark=True)
    pred = tmp_path / "pred"
    pred.mkdir()
    for n in mt.scenes:
        gt = bench_reader.read(n).labels
        np.save(pred / f"{n}.npy", np.maximum(gt, 0))
    identity = Matching(classes=tuple(range(16)), class_names=NUSCENES_CLASSES,
                        rules=("hungarian",) * 16, split="val", scenes=mt.scenes,
                        checkpoint="", source=mt.source)
    s = export_split(pred, identity, "nuscenes", tmp_path / "sub", store=store,
                     names=list(mt.scenes), split="val", show_progress=False)
    assert s["eval_set"] == "mini_val"
    assert benchmark_split(s, bench_reader)["mIoU"] == 1.0
    assert _devkit_eval(devkit, nus_tree, tmp_path / "sub")["miou"] == 1.0


def test_export_cli_writes_one_parquet_row_per_point_in_file_order(nus_job, nus_tree, tmp_path):
    import pyarrow.parquet as pq

    res = _logosp("export", nus_job, "--format", "parquet", "--out", tmp_path / "t")
    assert res.returncode == 0, res.stderr
    assert "classes by" in res.stdout and "split 'val'" in res.stdout
    t = pq.read_table(tmp_path / "t" / "val.parquet", use_threads=False)
    assert t.column_names == ["scene", "point", "x", "y", "z", "kept", "cluster", "class_id",
                              "class_name"]
    col = {c: t.column(c).to_numpy() for c in t.column_names
           if c not in ("scene", "class_name")}
    scenes = np.asarray(t.column("scene").to_pylist())
    class_names = t.column("class_name").to_pylist()
    mt = load_matching(nus_job / "matching.json")
    from logosp.data.nuscenes import NuScenesReader

    reader = NuScenesReader(nus_tree)
    assert sorted(set(scenes.tolist())) == sorted(mt.scenes)
    for scene in mt.scenes:
        rows = scenes == scene
        sweep = np.fromfile(nus_tree / reader.index()[scene]["lidar"], np.float32).reshape(-1, 5)
        assert col["point"][rows].tolist() == list(range(len(sweep)))
        np.testing.assert_array_equal(np.stack([col[c][rows] for c in "xyz"], 1), sweep[:, :3])
        clusters = np.load(nus_job / "pred" / f"{scene}.npy")
        np.testing.assert_array_equal(col["cluster"][rows], clusters)
        np.testing.assert_array_equal(col["class_id"][rows], mt.apply(clusters))
    assert all(NUSCENES_CLASSES[i] == n for i, n in zip(col["class_id"], class_names))


def test_logosp_evaluate_writes_the_same_matching(nus_job, nus_tree, tmp_path):
    """``logosp evaluate`` on the job's evaluation scenes: the same clusters and classes as
    the job's matching, and an export with it names it."""
    from logosp.evaluation import checkpoint_digest

    ckpt = nus_job / json.loads((nus_job / "metrics.json").read_text())["run"] / "checkpoint.pt"
    res = _logosp("evaluate", ckpt, "--store", nus_job / "store", "--scenes", "tok0103,tok0916",
                  "--out", tmp_path / "ev")
    assert res.returncode == 0, res.stderr
    ev, job = load_matching(tmp_path / "ev"), load_matching(nus_job)
    assert ev.classes == job.classes and ev.rules == job.rules
    assert ev.checkpoint == checkpoint_digest(ckpt) and ev.scenes == job.scenes
    assert ev.source["store"] == str(nus_job / "store") and ev.source["dataset"] == "nuscenes"
    res = _logosp("export", nus_job, "--matching", tmp_path / "ev" / "matching.json", "--root",
                  nus_tree, "--split", "val", "--format", "nuscenes", "--out", tmp_path / "n")
    assert res.returncode == 0, res.stderr
    exp = json.loads((tmp_path / "n" / "export.json").read_text())
    assert exp["matching"]["file"] == str(tmp_path / "ev" / "matching.json")
    assert exp["matching"]["split"] == "scenes" and exp["eval_set"] == "mini_val"
    # The same files, and the same benchmark numbers, as the job's submission stage.
    for f in (nus_job / "submission" / "lidarseg" / "mini_val").iterdir():
        assert (tmp_path / "n" / "lidarseg" / "mini_val" / f.name).read_bytes() == f.read_bytes()
    bench = json.loads((nus_job / "metrics.json").read_text())["benchmark"]
    assert exp["benchmark"]["mIoU"] == bench["mIoU"]


def test_predict_with_matching_and_format_writes_the_same_files(nus_job, tmp_path):
    """``logosp predict --matching --format nuscenes``: class ids predicted, exported into
    ``DIR/submission/`` byte for byte as the job's stage wrote them."""
    ckpt = nus_job / json.loads((nus_job / "metrics.json").read_text())["run"] / "checkpoint.pt"
    res = _logosp("predict", ckpt, "--store", nus_job / "store", "--scenes", "tok0103,tok0916",
                  "--out", tmp_path / "p", "--matching", nus_job / "matching.json", "--format",
                  "nuscenes", "--no-ply", "--no-store")
    assert res.returncode == 0, res.stderr
    job = sorted((nus_job / "submission" / "lidarseg" / "mini_val").iterdir())
    ours = sorted((tmp_path / "p" / "submission" / "lidarseg" / "all").iterdir())
    assert [f.name for f in ours] == [f.name for f in job]
    assert all(a.read_bytes() == b.read_bytes() for a, b in zip(ours, job))


def _unlabelled_run(tmp_path: Path) -> Path:
    """A run whose one scene has no labels, no matching.json."""
    from logosp.data.scene import Scene
    from logosp.data.store import SceneStore

    run = tmp_path / "unlabelled"
    store = SceneStore(run / "store")
    rng = np.random.default_rng(0)
    store.write(Scene(name="a", xyz=rng.random((50, 3), dtype=np.float32),
                      rgb=np.zeros((50, 3), np.uint8), labels=None,
                      class_names=("wall", "floor")))
    (run / "pred").mkdir()
    np.save(run / "pred" / "a.npy", rng.integers(0, 2, 50))
    return run


def test_a_split_without_labels_uses_the_runs_matching(tmp_path):
    import pyarrow.parquet as pq

    run = _unlabelled_run(tmp_path)
    Matching(classes=(1, 0), class_names=("wall", "floor"), rules=("hungarian",) * 2,
             split="val", scenes=("b", "c"), checkpoint="abc").save(run / "matching.json")
    res = _logosp("export", run, "--split", "all", "--format", "parquet", "--out", tmp_path / "t")
    assert res.returncode == 0, res.stderr
    t = pq.read_table(tmp_path / "t" / "all.parquet", use_threads=False).to_pydict()
    clusters = np.load(run / "pred" / "a.npy")
    assert t["class_id"] == (1 - clusters).tolist()
    exp = json.loads((tmp_path / "t" / "export.json").read_text())
    assert exp["matching"] == {"file": str(run / "matching.json"), "split": "val",
                               "n_scenes": 2, "checkpoint": "abc", "n_clusters": 2}


def _other_class_count(nus_job: Path, tmp_path: Path) -> Path:
    mt = load_matching(nus_job / "matching.json")
    other = Matching(classes=tuple(i % 16 for i in range(20)), class_names=NUSCENES_CLASSES,
                     rules=("unseen",) * 20, split="val", scenes=mt.scenes, checkpoint="other",
                     source=mt.source)
    return other.save(tmp_path / "other.json")


@pytest.mark.parametrize("case", ["no matching and no labels", "another class count",
                                  "no predictions"])
def test_bad_input_is_one_line_and_exit_2(case, nus_job, tmp_path):
    if case == "no matching and no labels":
        args = [_unlabelled_run(tmp_path), "--split", "all", "--format", "parquet"]
        want = "no matching.json and none of its 1 scenes has labels"
    elif case == "another class count":
        args = [nus_job, "--format", "parquet", "--matching", _other_class_count(nus_job, tmp_path)]
        want = "16 clusters, but the matching maps 20"
    else:
        run = tmp_path / "nopred"
        run.mkdir()
        (run / "matching.json").write_text((nus_job / "matching.json").read_text())
        args = [run, "--format", "nuscenes", "--store", nus_job / "store"]
        want = "no predictions"
    res = _logosp("export", *args, "--out", tmp_path / "x")
    assert res.returncode == 2, res.stdout + res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and want in lines[0], res.stderr
    assert not (tmp_path / "x" / "export.json").exists()


# ------------------------------------------------------------------- the benchmarks' rules
def test_nuscenes_rule_leaves_out_index_0_and_classes_absent_from_both():
    conf = np.zeros((17, 17), np.int64)
    conf[1, 1], conf[1, 2] = 3, 1      # barrier: 3 right, 1 as bicycle
    conf[0, 1] = 9                     # ignored ground truth: not counted
    conf[4, 4] = 2                     # car: all right
    miou, iou = nuscenes_iou(conf)
    assert iou[1] == 0.75 and iou[2] == 0.0 and iou[4] == 1.0
    assert np.isnan(iou[0]) and np.isnan(iou[3])
    assert miou == pytest.approx((0.75 + 0.0 + 1.0) / 3)


def test_semantickitti_rule_counts_every_class_in_the_mean():
    """evaluate_semantics.py: rows are predictions, columns ground truth; the unlabelled
    column is zeroed; the mean runs over all 19 classes (absent ones score 0)."""
    conf = np.zeros((20, 20), np.int64)
    conf[1, 1], conf[2, 1] = 3, 1      # car: 3 right, 1 predicted bicycle
    conf[1, 0] = 5                     # unlabelled points predicted car: ignored
    conf[9, 9] = 4                     # road: all right
    miou, iou = semantickitti_iou(conf)
    assert iou.shape == (19,)
    assert iou[0] == pytest.approx(0.75) and iou[1] == 0.0 and iou[8] == pytest.approx(1.0)
    assert miou == pytest.approx(1.75 / 19)


def test_scannet_rule_counts_only_valid_ground_truth():
    """evaluate_semantic_label.py: vertices of invalid ground truth are not counted; a
    prediction of an invalid id is a false negative; undefined classes leave the mean."""
    conf = np.zeros((41, 41), np.int64)
    conf[1, 1], conf[1, 13] = 4, 1     # wall: 4 right, 1 predicted 13 (not a benchmark id)
    conf[2, 2], conf[1, 2] = 2, 0
    conf[2, 1] = 1                     # floor predicted wall: FP of wall, FN of floor
    conf[13, 1] = 7                    # invalid ground truth: not counted
    miou, iou = scannet_iou(conf)
    assert iou[0] == pytest.approx(4 / 6) and iou[1] == pytest.approx(2 / 3)
    assert np.isnan(iou[2:]).all() and miou == pytest.approx((4 / 6 + 2 / 3) / 2)


def _store_of(reader, path):
    from logosp.data.store import SceneStore
    from logosp.distributed.prepare import prepare_dataset

    prepare_dataset(reader, path, split="all", use_ray=False)
    return SceneStore(path, create=False)


def _ground_truth_predictions(store, reader, names, pred: Path) -> None:
    pred.mkdir()
    for n in names:
        np.save(pred / f"{n}.npy", np.maximum(reader.read(n).labels, 0))


def test_semantickitti_ground_truth_exported_as_raw_ids(shared_data, tmp_path):
    from logosp.data.readers import get_reader

    root = layouts.semantickitti(shared_data, tmp_path / "kitti", images=False)
    reader = get_reader("semantickitti", root, "raw", load_frames=False)
    store = _store_of(reader, tmp_path / "store")
    names = store.names()
    _ground_truth_predictions(store, reader, names, tmp_path / "pred")
    identity = Matching(classes=tuple(range(19)), class_names=SEMANTICKITTI_CLASSES,
                        rules=("hungarian",) * 19, split="all", scenes=tuple(names),
                        checkpoint="", source={})
    s = export_split(tmp_path / "pred", identity, "semantickitti", tmp_path / "sub",
                     store=store, names=names, split="all", show_progress=False)
    present = set()
    for n in names:
        seq, frame = n.split("_")
        raw_gt = np.fromfile(root / "sequences" / seq / "labels" / f"{frame}.label", np.uint32)
        written = np.fromfile(tmp_path / "sub" / "sequences" / seq / "predictions" /
                              f"{frame}.label", np.uint32)
        assert written.shape == raw_gt.shape  # one per point of the velodyne scan
        from logosp.data.semantickitti import semantickitti_labels

        gt = semantickitti_labels(raw_gt)
        np.testing.assert_array_equal(semantickitti_labels(written)[gt >= 0], gt[gt >= 0])
        present |= set(gt[gt >= 0].tolist())
    b = benchmark_split(s, reader)
    assert all((b["per_class_iou"][c] == pytest.approx(1.0)) == (i in present)
               for i, c in enumerate(SEMANTICKITTI_CLASSES))
    assert b["mIoU"] == pytest.approx(len(present) / 19)


def test_scannet_ground_truth_exported_scores_one(shared_data, tmp_path):
    from logosp.data.io import read_ply_vertices
    from logosp.data.readers import get_reader

    root = layouts.scannet_raw(shared_data, tmp_path / "scannet")
    reader = get_reader("scannet", root, "raw", load_frames=False)
    store = _store_of(reader, tmp_path / "store")
    names = store.names()[:1]
    _ground_truth_predictions(store, reader, names, tmp_path / "pred")
    identity = Matching(classes=tuple(range(20)), class_names=SCANNET_CLASSES,
                        rules=("hungarian",) * 20, split="all", scenes=tuple(names),
                        checkpoint="", source={})
    s = export_split(tmp_path / "pred", identity, "scannet", tmp_path / "sub", store=store,
                     names=names, split="all", show_progress=False)
    ids = np.loadtxt(tmp_path / "sub" / f"{names[0]}.txt", dtype=np.int64)
    xyz, _ = read_ply_vertices(next(root.rglob(f"{names[0]}_vh_clean_2.ply")))
    assert ids.shape == (xyz.shape[0],)
    assert set(ids.tolist()) <= {1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34,
                                 36, 39}
    assert benchmark_split(s, reader)["mIoU"] == 1.0


# ----------------------------------------------------------------- every point of the file
def test_fill_dropped_takes_the_nearest_kept_point():
    xyz = np.array([[0, 0, 0], [10, 0, 0], [9.0, 0, 0], [np.nan, 0, 0], [1, 0, 0],
                    [np.inf, 1, 1], [20, 0, 0]])
    kept = np.array([True, True, False, False, False, False, True])
    out = fill_dropped(np.array([7, 8, 9]), xyz, kept)
    # KD-tree for finite points (9 m is nearest the 10 m point, 1 m the origin); in file
    # order for the others (index 3 is nearer index 1, index 5 nearer index 6).
    assert out.tolist() == [7, 8, 8, 8, 7, 9, 9]


def test_scans_with_dropped_points_export_every_point_in_order(tmp_path):
    """Your own scans: points with NaN coordinates are dropped by the reader; the parquet
    table still has one row per point of the file, in order, each with a class."""
    import pyarrow.parquet as pq

    from logosp.data.readers import get_reader

    root = tmp_path / "scans"
    root.mkdir()
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.random((40, 3)) * 4, np.full((40, 3), 128.0)], axis=1)
    pts[[0, 5, 6, 39], :3] = np.nan
    np.save(root / "room.npy", pts.astype(np.float32))
    reader = get_reader("scans", root, "raw", num_classes=3)
    store = _store_of(reader, tmp_path / "store")
    kept = np.isfinite(pts[:, :3]).all(axis=1)
    clusters = (np.arange(40) % 4).astype(np.int64)
    clusters[~kept] = -1  # as the jobs write them: one label per file point, -1 if dropped
    (tmp_path / "pred").mkdir()
    np.save(tmp_path / "pred" / "room.npy", clusters)
    mt = Matching(classes=(2, 0, 1, 1), class_names=("a", "b", "c"),
                  rules=("hungarian", "hungarian", "hungarian", "majority"), split="all",
                  scenes=("room",), checkpoint="",
                  source={"dataset": "scans", "format": "raw", "root": str(root),
                          "reader_options": {"num_classes": 3}})
    s = export_split(tmp_path / "pred", mt, "parquet", tmp_path / "t", store=store,
                     names=["room"], split="all", show_progress=False)
    assert s["n_points"] == 40 and s["n_filled"] == 4
    t = pq.read_table(tmp_path / "t" / "all.parquet", use_threads=False).to_pydict()
    assert t["point"] == list(range(40)) and t["kept"] == kept.tolist()
    # Dropped points without coordinates: the nearest kept point in file order.
    want = clusters.copy()
    want[[0, 5, 6, 39]] = clusters[[1, 4, 7, 38]]
    assert t["cluster"] == want.tolist()
    assert t["class_id"] == np.asarray(mt.classes)[want].tolist()


def test_completed_matching_gives_every_cluster_a_class():
    classes, rules = complete_matching({0: 1, 1: 0}, [[0, 9], [8, 0], [1, 5], [0, 0], [0, 0]],
                                       5)
    assert classes.tolist() == [1, 0, 1, 1, 1] and rules[2:] == ["majority", "unseen",
                                                                   "unseen"]
    with pytest.raises(InputError, match="another checkpoint"):
        Matching(classes=tuple(classes.tolist()), class_names=("x", "y"),
                 rules=tuple(rules), split="s", scenes=(), checkpoint="").apply([5])


def test_docstring_examples_run():
    import doctest

    from logosp.evaluation import matching, submission

    for mod in (matching, submission):
        res = doctest.testmod(mod)
        assert res.failed == 0 and res.attempted >= 2, mod.__name__
