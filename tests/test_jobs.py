"""The dataset jobs as users run them: ``python jobs/<dataset>.py`` (and ``ray job submit``)
on tiny datasets in their published layouts, built from the real samples, with a random
ViT-S/14 checkpoint and one epoch per phase."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import _layouts as layouts
from _layouts import COMMON, INDOOR, OUTDOOR
from _layouts import JOB_ENV as ENV

REPO = Path(__file__).resolve().parents[1]


def _sets(*groups) -> list:
    return [a for g in groups for item in g for a in ("--set", item)]


@pytest.fixture(scope="session")
def weights(tmp_path_factory) -> Path:
    return layouts.random_vits14(tmp_path_factory.mktemp("weights") / "dinov2_vits14.pth")


@pytest.fixture(scope="session")
def data(shared_data, tmp_path_factory):
    """Every fixture dataset, built once per session (a second or two in all)."""
    base = tmp_path_factory.mktemp("datasets")
    return {
        "scannet_raw": layouts.scannet_raw(shared_data, base / "scannet_raw"),
        "scannet_toolkit": layouts.scannet_toolkit(shared_data, base / "scannet_toolkit"),
        "s3dis": layouts.s3dis(shared_data, base / "s3dis"),
        "nuscenes_raw": layouts.nuscenes_raw(shared_data, base / "nuscenes"),
        "nuscenes_info": layouts.nuscenes_info(shared_data, base / "nuscenes_info"),
        "kitti": layouts.semantickitti(shared_data, base / "kitti"),
        "kitti_noimg": layouts.semantickitti(shared_data, base / "kitti_noimg", images=False),
    }


def _job(dataset, root, out, weights, *extra, sets=()):
    cmd = [sys.executable, str(REPO / "jobs" / f"{dataset}.py"), "--root", str(root),
           "--out", str(out), "--workers", "0", "--train-workers", "0", *extra]
    if weights is not None:
        cmd += ["--weights", str(weights)]
    cmd += _sets(COMMON, sets)
    return subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=600)


def _readable(text: str) -> None:
    """No progress-bar fragments and no Ray noise in a job's log."""
    assert "\r" not in text and "it/s" not in text, text[-2000:]
    for noise in ("PlacementGroupCleaner", "Failed to query Ray Train", "TrainController",
                  "Reporting training result", "INFO worker.py", "Traceback"):
        assert noise not in text, (noise, text[-3000:])


CASES = {
    # case: (job, data key, extra args, overrides)
    "scannet-raw": ("scannet", "scannet_raw", ["--option", "frame_stride=1"], INDOOR),
    "scannet-toolkit": ("scannet", "scannet_toolkit", ["--format", "toolkit"], INDOOR),
    "s3dis": ("s3dis", "s3dis", ["--option", "frame_stride=1"], INDOOR),
    "nuscenes-info": ("nuscenes", "nuscenes_info", [], OUTDOOR),
    "semantickitti": ("semantickitti", "kitti", [], OUTDOOR),
}


@pytest.fixture(scope="session")
def in_process(data, weights, tmp_path_factory):
    """``case -> (out, completed process, metrics)`` of the case's job run in one process
    (``--workers 0 --train-workers 0``), each run once per session."""
    runs = {}

    def run(case):
        if case not in runs:
            job, key, extra, sets = CASES[case]
            out = tmp_path_factory.mktemp(case) / "out"
            res = _job(job, data[key], out, weights, *extra, sets=sets)
            assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
            runs[case] = (out, res, json.loads((out / "metrics.json").read_text()))
        return runs[case]

    return run


@pytest.mark.parametrize("case", sorted(CASES))
def test_job_end_to_end(case, in_process):
    job = CASES[case][0]
    out, res, m = in_process(case)
    _readable(res.stdout + res.stderr)
    assert m["dataset"] == job and m["distillation"] is True and m["encoder"] == "dinov2"
    assert 0 <= m["mIoU"] <= 1 and m["n_train_scenes"] >= 2 and m["n_eval_scenes"] >= 1
    assert (out / m["run"] / "checkpoint.pt").is_file() and m["run"].startswith("runs/")
    assert json.loads((out / "failures.json").read_text()) == []
    for stage in ("prepare train", "features", "superpoints", "evaluate"):
        assert m["stages"][stage]["failed"] == 0
        assert f"{stage}: " in res.stdout
    assert "distill: epoch 1/1" in res.stdout and "segment round 0: epoch 1/1" in res.stdout


def test_semantickitti_without_images_trains_without_distillation(data, tmp_path):
    out = tmp_path / "out"
    res = _job("semantickitti", data["kitti_noimg"], out, None, sets=OUTDOOR)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["distillation"] is False and m["encoder"] is None
    assert any("without distillation" in n for n in m["notes"])
    assert "trains without distillation" in res.stdout and "distill: epoch" not in res.stdout
    # The one rule for scenes without frames: their colour and normal descriptors.
    feats = m["stages"]["features"]
    assert feats["with_frames"] == [] and len(feats["without_frames"]) == m["n_train_scenes"]
    assert "scene(s) without frames (points)" in res.stdout
    assert 0 <= m["mIoU"] <= 1


@pytest.mark.ray
def test_grouper_distributed_groups_the_rounds_on_ray_workers(data, tmp_path):
    """``--grouper distributed`` with ``--workers 0 --train-workers 0``: the only Ray in the
    job is the grouping's (a local instance it starts), each scene's superpoint features
    written to the store, read by Ray tasks as the chunks of one dask array and grouped by
    two actors."""
    from logosp.training.pseudo_labels import load_pseudo_labels

    out = tmp_path / "out"
    res = _job("semantickitti", data["kitti_noimg"], out, None, "--grouper", "distributed",
               sets=OUTDOOR)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    _readable(res.stdout + res.stderr)
    m = json.loads((out / "metrics.json").read_text())
    assert m["grouper"] == "distributed" and 0 <= m["mIoU"] <= 1
    assert "superpoints grouped (distributed)" in res.stdout
    info = load_pseudo_labels(out / m["run"], 0)[2]
    g = info["grouping"]
    assert g["method"] == "distributed" and g["num_workers"] == 2
    assert sum(g["worker_rows"]) == info["n_superpoints"] > 0


def test_nuscenes_rerun_reuses_stages_and_trains_a_new_run_folder(nuscenes_job, tmp_path):
    # The first run: conftest's (test_object_store.py's bucket job compares with it), copied.
    out = tmp_path / "out"
    shutil.copytree(nuscenes_job["out"], out)
    root, weights = nuscenes_job["root"], nuscenes_job["weights"]
    m1 = json.loads((out / "metrics.json").read_text())
    assert m1["split"] == {"train": "train", "eval": "val"} and m1["n_train_scenes"] == 3
    for stage in ("prepare train", "features", "superpoints"):
        assert f"{stage}: 3 scenes: 3 done, 0 already done" in nuscenes_job["stdout"], stage
    # Another training setting: the store, features and superpoints are reused.
    second = _job("nuscenes", root, out, weights, sets=OUTDOOR + ["segment.logit_scale=5.0"])
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    for line in ("prepare train: 3 scenes: 0 done, 3 already done",
                 "features: 3 scenes: 0 done, 3 already done",
                 "superpoints: 3 scenes: 0 done, 3 already done"):
        assert line in second.stdout, second.stdout
    m2 = json.loads((out / "metrics.json").read_text())
    assert m2["run"] != m1["run"] and (out / m1["run"] / "metrics.json").is_file()
    assert json.loads((out / m2["run"] / "metrics.json").read_text())["run"] == m2["run"]
    # The same configuration again: nothing to train, same numbers.
    third = _job("nuscenes", root, out, weights, sets=OUTDOOR + ["segment.logit_scale=5.0"])
    assert third.returncode == 0 and ": epoch" not in third.stdout
    assert json.loads((out / "metrics.json").read_text())["mIoU"] == m2["mIoU"]


def test_failing_scenes_are_skipped_recorded_and_fail_the_exit_code(data, weights, tmp_path):
    root = tmp_path / "nusc"
    shutil.copytree(data["nuscenes_raw"], root)
    bad = root / "samples" / "LIDAR_TOP" / "tok0655__LIDAR_TOP.pcd.bin"
    bad.write_bytes(bad.read_bytes()[:-3])
    out = tmp_path / "out"
    res = _job("nuscenes", root, out, weights, sets=OUTDOOR)
    assert res.returncode == 1, res.stdout[-3000:] + res.stderr[-3000:]
    fails = json.loads((out / "failures.json").read_text())
    assert fails == [{"scene": "tok0655", "stage": "prepare", "file": str(bad),
                      "error": fails[0]["error"]}]
    assert "not a whole number" in fails[0]["error"]
    assert "prepare: skipped scene tok0655" in res.stdout and "exiting with status 1" in res.stdout
    m = json.loads((out / "metrics.json").read_text())
    assert m["n_failed"] == 1 and m["n_train_scenes"] == 2 and m["stages"]["prepare train"][
        "failed"] == 1
    again = _job("nuscenes", root, out, weights, "--max-failed", "1", sets=OUTDOOR)
    assert again.returncode == 0, again.stdout[-2000:]
    assert "within --max-failed 1" in again.stdout


def test_feature_and_superpoint_failures_skip_the_scene(data, weights, tmp_path, monkeypatch):
    """The same policy for the later stages (in process: a patched stage fails one scene)."""
    import logosp.distributed.features as features
    import logosp.superpoints as superpoints
    from logosp.pipeline import JobSpec, run_job

    real_extract, real_compute = features.extract_scene_features, superpoints.compute

    def extract(scene, *a, **k):
        if scene.name == "tok0061":
            raise ValueError("projection exploded")
        return real_extract(scene, *a, **k)

    calls = []

    def compute(xyz, *a, **k):
        calls.append(len(xyz))
        if len(calls) == 1:
            raise RuntimeError("region growing exploded")
        return real_compute(xyz, *a, **k)

    monkeypatch.setattr(features, "extract_scene_features", extract)
    monkeypatch.setattr(superpoints, "compute", compute)
    lines = []
    res = run_job(JobSpec("nuscenes", str(tmp_path / "out"), root=str(data["nuscenes_raw"]),
                          weights=str(weights), workers=0, train_workers=0,
                          overrides=tuple(COMMON + OUTDOOR)), log=lines.append)
    stages = [(f["scene"], f["stage"]) for f in res.failures]
    assert stages == [("tok0061", "features"), ("tok0553", "superpoints")], res.failures
    assert res.exit_code == 1 and res.metrics["n_train_scenes"] == 1
    assert "features: skipped scene tok0061: ValueError: projection exploded" in lines


def _main(dataset, argv, capsys):
    from logosp.cli.run import job_main

    code = job_main(dataset, [str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_check_prints_the_plan_and_does_no_work(data, weights, tmp_path, capsys):
    out = tmp_path / "out"
    code, text, err = _main("nuscenes", ["--root", data["nuscenes_raw"], "--out", out,
                                         "--weights", weights, "--check",
                                         "--option", "max_distance=40",
                                         "--train-workers", "2", "--train-cpus", "4"], capsys)
    assert code == 0, err
    assert "splits    train=train (3 scenes), eval=val (1 scenes)" in text
    assert "2 Ray Train worker(s) of 4 CPUs" in text
    assert "max_distance=40" in text and "version=v1.0-mini" in text and "check: " in text
    assert not out.exists()


@pytest.mark.parametrize("argv, message", [
    (["--preset", "scannet-paper"], "preset: 'scannet-paper' is for 'scannet'"),
    (["--set", "segment.epoch=3"], "unknown field 'segment.epoch'"),
    (["--option", "frame_stride=2"], "do not apply to the nuscenes raw reader"),
    (["--version", "v1.0-trainval"], "v1.0-trainval"),
    (["--train-split", "test"], "v1.0-mini has no test scenes"),
    (["--eval-split", "mini_train", "--train-split", "bogus"], "split: expected one of"),
    (["--train-cpus", "0.5"], "train_cpus: expected a number >= 1 (CPUs per Ray Train worker)"),
])
def test_bad_inputs_fail_at_once_in_one_line(argv, message, data, weights, tmp_path, capsys):
    out = tmp_path / "out"
    code, _, err = _main("nuscenes", ["--root", data["nuscenes_raw"], "--out", out,
                                      "--weights", weights, *argv], capsys)
    assert code == 2 and message in err and err.count("\n") == 1, err
    assert not out.exists()


def test_mistyped_weights_fail_before_any_work(data, tmp_path):
    out = tmp_path / "out"
    wrong = tmp_path / "dinov2_vits14_pretrian.pth"
    res = subprocess.run([sys.executable, str(REPO / "jobs/scannet.py"), "--root",
                          str(data["scannet_raw"]), "--out", str(out), "--weights", str(wrong)],
                         env=ENV, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2
    assert res.stderr.startswith(f"scannet: error: {wrong}: no such file")
    assert res.stderr.count("\n") == 1 and not (out / "store").exists()


def test_parsers_of_every_job_take_the_shared_options():
    from logosp.cli.run import build_parser, job_spec

    shared = ["--out", "o", "--train-split", "all", "--eval-split", "val", "--max-failed", "3",
              "--check", "--views", "2", "--workers", "3", "--train-workers", "2", "--grouper",
              "dense", "--preset", "p", "--set", "seed=1", "--device", "cpu", "--gpu"]
    for dataset in ("scannet", "s3dis", "nuscenes", "semantickitti", "scans", "demo"):
        assert (REPO / "jobs" / f"{dataset}.py").is_file()
        extra = {"scans": ["--root", "r", "--classes", "5"], "demo": []}.get(
            dataset, ["--root", "r"])
        args = build_parser(dataset).parse_args(
            [*shared, *extra, "--option", "image_size=[798, 448]"])
        spec = job_spec(dataset, args)
        assert spec.check and spec.max_failed == 3 and spec.splits == ("all", "val")
        assert (spec.views, spec.workers, spec.train_workers, spec.grouper, spec.preset,
                spec.overrides, spec.device, spec.use_gpu) == (
            2, 3, 2, "dense", "p", ("seed=1",), "cpu", True)
        assert spec.reader_options == {"image_size": [798, 448]}
    args = build_parser("nuscenes").parse_args(["--root", "r", "--out", "o", "--version",
                                                "v1.0-mini", "--option", "version=x"])
    assert job_spec("nuscenes", args).reader_options == {"version": "v1.0-mini"}


#: One case per dataset job through ``ray job submit`` (the CI head), against its in-process
#: run with the same seed.
RAY_CASES = ("nuscenes-info", "s3dis", "scannet-raw", "semantickitti")
#: Equal to the last bit between one process and Ray tasks + Ray Train: everything up to the
#: pseudo-labels (the per-scene stages' arrays are compared too).
SAME = ("pseudo_labels", "rounds", "n_train_scenes", "n_eval_scenes", "split", "run")


def _history(run: Path) -> list:
    import csv

    with open(run / "history.csv") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.ray
@pytest.mark.slow
@pytest.mark.parametrize("case", RAY_CASES)
def test_job_through_ray_job_submit_equals_the_in_process_run(case, data, weights, tmp_path,
                                                               in_process, ray_dashboard):
    """Per-scene stages as Ray tasks (2 in flight) and training on a Ray Train group, as
    submitted to a cluster, against the same job in one process.

    Equal to the last bit: every per-scene array in the store, the pseudo-labels and their
    metrics. The epochs run under DDP on the Ray Train worker, whose float32 sums differ in
    the last bits (measured: scannet-raw segmentation loss 2.967796 in process, 2.967791 on
    Ray Train, 10 of 3,000 evaluated points predicted otherwise; semantickitti distillation
    loss 1.04421413 and 1.04421425): the losses agree to 1e-5 and the predictions on 99% of
    the points."""
    from logosp.data.store import SceneStore
    from logosp.distributed.features import FEATURE_KEYS

    job, key, extra, sets = CASES[case]
    url = ray_dashboard
    out = tmp_path / "job"
    ray_bin = Path(sys.executable).with_name("ray")
    cmd = [str(ray_bin), "job", "submit", "--address", url, "--working-dir", str(REPO),
           "--", sys.executable, f"jobs/{job}.py", "--root", str(data[key]),
           "--out", str(out), "--weights", str(weights), "--workers", "2",
           "--train-workers", "1", *extra, *_sets(COMMON, sets)]
    res = subprocess.run(cmd, env={**ENV, "RAY_ADDRESS": url}, capture_output=True, text=True,
                         timeout=900)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-3000:]
    job_log = res.stdout.split("------", 1)[-1]
    _readable(job_log.split("Job 'raysubmit")[0])
    m = json.loads((out / "metrics.json").read_text())
    assert (out / m["run"] / "ray_train").is_dir(), "training did not run on Ray Train"
    assert "workers   2 per-scene task(s) in flight, 1 Ray Train worker(s)" in job_log
    ref, _, want = in_process(case)
    for k in SAME:
        assert m[k] == want[k], (k, m[k], want[k])
    a, b = SceneStore(ref / "store", create=False), SceneStore(out / "store", create=False)
    assert a.names() == b.names()
    for name in a.names():
        sa, sb = a.load(name, frames=False), b.load(name, frames=False)
        np.testing.assert_array_equal(sa.xyz, sb.xyz, err_msg=name)
        for k in ("superpoints", *(FEATURE_KEYS if m["distillation"] else ())):
            # (an evaluation scene has no superpoints: only training scenes are grouped)
            assert a.has_array(name, k) == b.has_array(name, k), (name, k)
            if a.has_array(name, k):
                np.testing.assert_array_equal(a.load_array(name, k), b.load_array(name, k),
                                              err_msg=f"{name} {k}")
    ha, hb = _history(ref / want["run"]), _history(out / m["run"])
    assert [(h["phase"], h["round"], h["epoch"]) for h in ha] == \
        [(h["phase"], h["round"], h["epoch"]) for h in hb]
    for x, y in zip(ha, hb):
        assert float(y["loss"]) == pytest.approx(float(x["loss"]), rel=1e-5), (x, y)
    preds = sorted(p.name for p in (ref / "pred").glob("*.npy"))
    assert preds and preds == sorted(p.name for p in (out / "pred").glob("*.npy"))
    for p in preds:
        pa, pb = np.load(ref / "pred" / p), np.load(out / "pred" / p)
        assert pa.shape == pb.shape and (pa == pb).mean() >= 0.99, (p, (pa != pb).sum())
    if case == "scannet-raw":
        _open_job_page(out, m)


def _open_job_page(out: Path, m: dict) -> None:
    """One page the job wrote (``OUT/views/<scene>.html``) in headless Chromium: it draws
    every point of the scene, and its prediction legend names the dataset's classes."""
    import _browser
    from conftest import missing_infra

    why = _browser.missing()
    if why:
        missing_infra(why, "the job page check needs a headless Chromium")
    pages = sorted((out / "views").glob("*.html"))
    assert pages, "the job wrote no view page"
    scene = pages[0].stem
    n = int(np.load(out / "pred" / f"{scene}.npy").shape[0])
    with _browser.Browser(width=900, height=600) as b:
        b.open(pages[0])
        assert b.js("return window.logospViewer.drawn") == n
        b.call("setMode", "prediction")
        legend = b.js("return document.getElementById('legend').innerText")
        present = [c for c, iou in m["per_class_iou"].items() if iou is not None]
        assert present and all(c in legend for c in present), (present, legend)
        shot = b.screenshot()
        assert shot.reshape(-1, 3).std(axis=0).mean() > 10, "the page drew nothing"


@pytest.mark.ray
def test_relative_out_under_ray_job_submit_is_refused_before_any_work(ray_dashboard):
    """``ray job submit --working-dir .`` runs the job in Ray's temporary copy of the folder,
    one per node: a relative ``--out`` there is a store nobody finds. Refused in one line
    naming the option, exit 2, before the plan is printed or a stage starts."""
    ray_bin = Path(sys.executable).with_name("ray")
    cmd = [str(ray_bin), "job", "submit", "--address", ray_dashboard, "--working-dir",
           str(REPO), "--", sys.executable, "jobs/demo.py", "--out", "runs/mine",
           "--workers", "0", "--train-workers", "0"]
    res = subprocess.run(cmd, env={**ENV, "RAY_ADDRESS": ray_dashboard}, capture_output=True,
                         text=True, timeout=300)
    text = res.stdout + res.stderr
    assert res.returncode != 0 and "failed with exit code 2" in text, text[-3000:]
    # The job's own log, up to Ray's verdict (which repeats the log's tail).
    job_log = text.split("Running entrypoint for job", 1)[1].split("Job 'raysubmit", 1)[0]
    errors = [ln for ln in job_log.splitlines() if ln.startswith("demo: error: ")]
    assert len(errors) == 1, job_log[-3000:]
    assert errors[0].startswith("demo: error: --out runs/mine: a relative path under "
                                "`ray job submit` names a folder in Ray's temporary copy of "
                                "the working directory (")
    assert errors[0].endswith("pass an absolute path on a shared file system or a bucket "
                              "URI (s3://..., gs://...)")
    assert "dataset   demo" not in job_log and "prepare" not in job_log


def test_local_paths_are_made_absolute_and_refused_relative_under_a_submitted_job(
        data, weights, tmp_path, capsys, monkeypatch):
    """The plan prints every local path absolute; in a job of ``ray job submit`` (Ray gives
    its entrypoint ``RAY_JOB_CONFIG_JSON_ENV_VAR`` with the submission id) the same relative
    ``--root`` is refused in one line, exit 2, naming the option."""
    monkeypatch.chdir(tmp_path)
    root = os.path.relpath(data["nuscenes_raw"], tmp_path)
    argv = ["--root", root, "--out", "out", "--weights", os.path.relpath(weights, tmp_path),
            "--check"]
    code, text, err = _main("nuscenes", argv, capsys)
    assert code == 0, err
    assert f"dataset   nuscenes (raw layout) at {data['nuscenes_raw']}\n" in text
    assert f"DINOv2 ViT-S/14 from {weights}," in text
    assert f"output    {tmp_path / 'out'} (store/" in text
    monkeypatch.setenv("RAY_JOB_CONFIG_JSON_ENV_VAR", json.dumps(
        {"runtime_env": {}, "metadata": {"job_submission_id": "raysubmit_x"}}))
    code, text, err = _main("nuscenes", argv, capsys)
    assert code == 2 and err.count("\n") == 1 and "dataset   " not in text, err
    assert err.startswith(f"nuscenes: error: --root {root}: a relative path under "
                          "`ray job submit` names a folder in the working directory of job "
                          f"raysubmit_x ({tmp_path}), which other nodes do not share; pass "
                          "an absolute path on a shared file system or a bucket URI"), err
