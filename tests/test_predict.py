"""Inference at scale on new data: ``logosp predict`` (in this process and as Ray tasks,
resumable, ``failures.json``, ``--matching``) and ``jobs/scans.py --checkpoint`` through
``ray job submit``, both on the network of a tiny trained demo run."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from logosp.cli import main
from logosp.data.store import SceneStore
from logosp.evaluation import checkpoint_digest, load_trained, predict_labels
from logosp.evaluation.matching import Matching

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "LOGOSP_NO_PROGRESS": "1", "PYTHONPATH": str(REPO)}


def _predict(*args, ray: bool = False) -> subprocess.CompletedProcess:
    """``logosp predict ...`` as a user runs it; with ``ray``, on the Ray head of CI
    (``$RAY_ADDRESS``), else with no Ray address in the environment."""
    env = {k: v for k, v in ENV.items() if k != "RAY_ADDRESS"}
    if ray:
        env["RAY_ADDRESS"] = "127.0.0.1:6379"
    return subprocess.run([sys.executable, "-m", "logosp", "predict", *map(str, args)],
                          capture_output=True, text=True, env=env, timeout=600)


def _expected(checkpoint, store: SceneStore) -> dict:
    """Each scene's cluster ids computed here, with the functions the tasks call."""
    model, c, cfg, _ = load_trained(checkpoint)
    out = {}
    for n in store.names():
        s = store.load(n, frames=False)
        out[n] = predict_labels(model, s.xyz, s.rgb, c, voxel_size=cfg.network.voxel_size,
                                input_mode=cfg.network.input)
    return out


@pytest.fixture(scope="module")
def run(tiny_trained_run, tmp_path_factory):
    """The trained run's store copied (predictions are written into it) and the labels the
    checkpoint gives each of its scenes."""
    store = tmp_path_factory.mktemp("predict") / "store"
    shutil.copytree(tiny_trained_run["store"], store)
    ck = tiny_trained_run["checkpoint"]
    expected = _expected(ck, SceneStore(store, create=False))
    # A network that puts every point in one cluster would let a wrong mapping pass.
    assert len(np.unique(np.concatenate(list(expected.values())))) >= 2
    return {"store": store, "checkpoint": ck, "expected": expected}


def _labels(folder: Path) -> dict:
    return {p.stem: np.load(p) for p in sorted(folder.glob("*.npy"))}


def test_predict_in_process_and_on_ray_workers_agree_and_resume(run, tmp_path, ray_dashboard,
                                                                capsys):
    ck, store, expected = run["checkpoint"], run["store"], run["expected"]
    here, on_ray = tmp_path / "here", tmp_path / "ray"
    r = _predict(ck, "--store", store, "--out", here, "--workers", 0)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"scenes: {len(expected)} ({len(expected)} predicted, 0 already done, 0 failed)" \
        in r.stdout
    r = _predict(ck, "--store", store, "--out", on_ray, "--workers", 2, "--no-store", ray=True)
    assert r.returncode == 0, r.stderr[-2000:]
    a, b = _labels(here), _labels(on_ray)
    assert sorted(a) == sorted(b) == sorted(expected)
    from plyfile import PlyData

    for n, lab in expected.items():
        np.testing.assert_array_equal(a[n], lab, err_msg=n)
        np.testing.assert_array_equal(b[n], lab, err_msg=n)
        np.testing.assert_array_equal(SceneStore(store).load_array(n, "prediction"), lab)
        # The tasks' PLYs too (tests/test_evaluate_cli.py checks the in-process ones).
        for folder in (here, on_ray):
            ply = PlyData.read(str(folder / f"{n}.ply"))
            np.testing.assert_array_equal(ply["vertex"]["label"], lab, err_msg=f"{folder}: {n}")
    assert json.loads((here / "failures.json").read_text()) == []
    rec = json.loads((here / "predict.json").read_text())
    assert rec["checkpoint"] == checkpoint_digest(ck) and rec["matching"] is None
    # A rerun skips every scene (nothing rewritten); a lost output is redone alone. (In this
    # process: the command's own entry point, without another torch import.)
    stamps = {p.name: p.stat().st_mtime_ns for p in here.iterdir() if p.suffix in (".npy", ".ply")}
    first = sorted(expected)[0]
    (here / f"{first}.ply").unlink()
    args = ["predict", str(ck), "--store", str(store), "--out", str(here), "--workers", "0"]
    capsys.readouterr()
    assert main(args) == 0
    assert f"(1 predicted, {len(expected) - 1} already done, 0 failed)" in capsys.readouterr().out
    assert main(args) == 0
    assert f"(0 predicted, {len(expected)} already done, 0 failed)" in capsys.readouterr().out
    after = {p.name: p.stat().st_mtime_ns for p in here.iterdir() if p.suffix in (".npy", ".ply")}
    changed = sorted(k for k in stamps if stamps[k] != after[k])
    assert changed == [f"{first}.npy", f"{first}.ply"], changed


def _matching(ck, n_clusters: int, path: Path) -> Matching:
    """A matching of ``n_clusters`` clusters onto three classes (cluster k -> class k % 3)."""
    m = Matching(classes=tuple(k % 3 for k in range(n_clusters)),
                 class_names=("wall", "floor", "other"), rules=("hungarian",) * n_clusters,
                 split="val", scenes=("room_0003",), checkpoint=checkpoint_digest(ck))
    m.save(path)
    return m


def test_matching_gives_class_ids_and_redoes_a_folder_of_cluster_ids(run, tmp_path, capsys):
    ck, store, expected = run["checkpoint"], run["store"], run["expected"]
    n_clusters = load_trained(ck)[1].shape[0]
    m = _matching(ck, n_clusters, tmp_path / "matching.json")
    out = tmp_path / "pred"
    assert main(["predict", str(ck), "--store", str(store), "--out", str(out), "--workers",
                 "0", "--no-ply"]) == 0
    np.testing.assert_array_equal(_labels(out)["room_0000"], expected["room_0000"])
    capsys.readouterr()
    # The same folder with the matching: every scene is redone, with class ids.
    assert main(["predict", str(ck), "--store", str(store), "--out", str(out), "--workers",
                 "0", "--no-ply", "--matching", str(tmp_path / "matching.json")]) == 0
    printed = capsys.readouterr().out
    assert f"({len(expected)} predicted, 0 already done" in printed and "class ids" in printed
    got = _labels(out)
    for n, lab in expected.items():
        np.testing.assert_array_equal(got[n], np.asarray(m.classes)[lab], err_msg=n)
        # The store keeps the cluster ids (what an evaluation matches).
        np.testing.assert_array_equal(SceneStore(store).load_array(n, "prediction"), lab)
    assert json.loads((out / "predict.json").read_text())["matching"] is not None


def _refused(capsys, *args) -> str:
    """The one line ``logosp predict ARGS`` prints when it refuses (exit status 2)."""
    capsys.readouterr()
    rc = main(["predict", *map(str, args)])
    err = capsys.readouterr().err
    assert rc == 2, (rc, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_bad_inputs_are_refused_before_any_work(run, tmp_path, capsys):
    import torch

    ck, store = run["checkpoint"], run["store"]
    out = tmp_path / "never"
    # As a user sees it: one line on stderr, exit status 2.
    r = _predict(tmp_path / "nope.pt", "--store", store, "--out", out)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        f"logosp predict: error: {tmp_path / 'nope.pt'}: checkpoint not found"], r.stderr
    # A matching of another class count.
    _matching(ck, 5, tmp_path / "m5.json")
    err = _refused(capsys, ck, "--store", store, "--out", out, "--matching", tmp_path / "m5.json")
    assert str(ck) in err and "12 clusters" in err and "maps 5" in err
    # A matching of another checkpoint (same class count: its cluster ids mean other things).
    other = Matching(classes=(0,) * 12, class_names=("a",), rules=("hungarian",) * 12,
                     split="val", scenes=(), checkpoint="0123456789abcdef")
    other.save(tmp_path / "other.json")
    err = _refused(capsys, ck, "--store", store, "--out", out, "--matching",
                   tmp_path / "other.json")
    assert "other.json: the matching of checkpoint 0123456789abcdef" in err
    # A corrupt checkpoint, one that would run code when unpickled.
    (tmp_path / "bad.pt").write_bytes(b"PK\x03\x04 truncated")
    err = _refused(capsys, tmp_path / "bad.pt", "--store", store, "--out", out)
    assert f"{tmp_path / 'bad.pt'}: cannot read checkpoint" in err
    torch.save({"phase": "segment", "model": os.system}, tmp_path / "evil.pt")
    err = _refused(capsys, tmp_path / "evil.pt", "--store", store, "--out", out)
    assert "evil.pt: refusing to load checkpoint" in err
    # Not a store, and a store without the scenes asked for.
    (tmp_path / "empty").mkdir()
    err = _refused(capsys, ck, "--store", tmp_path / "empty", "--out", out)
    assert "no scene store here (missing store.json)" in err
    err = _refused(capsys, ck, "--store", store, "--out", out, "--scenes", "room_9")
    assert "['room_9'] not in the store" in err
    # A folder of files that are not predictions is never overwritten.
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "room_0000.ply").write_bytes(b"my own scan")
    err = _refused(capsys, ck, "--store", store, "--out", tmp_path / "mine", "--workers", 0)
    assert "room_0000.ply" in err and "not a prediction folder" in err
    assert (tmp_path / "mine" / "room_0000.ply").read_bytes() == b"my own scan"
    assert not out.exists()


# --------------------------------------------------------------------- jobs/scans.py
@pytest.fixture(scope="module")
def new_scans(shared_data, tmp_path_factory):
    """A folder of new scans: two clouds cut from the ScanNet sample (one with a point of
    NaN coordinates, which the reader drops), and one unreadable file."""
    root = tmp_path_factory.mktemp("new_scans")
    vert = np.load(shared_data / "scannet" / "scene0000_00" / "vert.npy")
    a = vert[::30].astype(np.float32)
    a[7, :3] = np.nan
    np.save(root / "office_a.npy", a)
    np.save(root / "office_b.npy", vert[15::30].astype(np.float32))
    (root / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\n")
    return root


def test_scans_job_with_a_checkpoint_segments_without_training(run, new_scans, tmp_path,
                                                               ray_dashboard):
    ck = run["checkpoint"]
    out = tmp_path / "job"
    ray_bin = Path(sys.executable).with_name("ray")
    # The runtime env's excludes keep other virtualenvs beside the project out of the upload.
    # The job's stages run in its driver (--workers 0): the predict stage's Ray tasks are
    # the first test's (and test_scans' job's), and tasks queued behind other jobs on a shared
    # head would only make this one slower.
    cmd = [str(ray_bin), "job", "submit", "--address", ray_dashboard, "--working-dir",
           str(REPO), "--runtime-env-json", json.dumps({"excludes": ["/.venv*"]}), "--",
           sys.executable, "jobs/scans.py", "--root", str(new_scans), "--out", str(out),
           "--checkpoint", str(ck), "--workers", "0", "--views", "0", "--max-failed", "1"]
    r = subprocess.run(cmd, env={**ENV, "RAY_ADDRESS": ray_dashboard}, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    assert "train" not in m["stages"] and "features" not in m["stages"]
    assert m["stages"]["predict"]["done"] == 2 and m["checkpoint"] == str(ck)
    fails = json.loads((out / "failures.json").read_text())
    assert [(f["scene"], f["stage"]) for f in fails] == [("broken", "prepare")]
    # The same labels as `logosp predict` of the job's store in this process, spread to every
    # point of each file (-1 for the point the reader dropped).
    here = tmp_path / "here"
    assert main(["predict", str(ck), "--store", str(out / "store"), "--out", str(here),
                 "--workers", "0", "--no-store", "--no-ply"]) == 0
    mine = _labels(here)
    assert sorted(mine) == ["office_a", "office_b"]
    job_b = np.load(out / "pred" / "office_b.npy")
    np.testing.assert_array_equal(job_b, mine["office_b"])
    job_a = np.load(out / "pred" / "office_a.npy")
    n_a = np.load(new_scans / "office_a.npy").shape[0]
    assert job_a.shape == (n_a,) and job_a[7] == -1
    np.testing.assert_array_equal(np.delete(job_a, 7), mine["office_a"])


def test_scans_job_refuses_a_bad_checkpoint_before_any_work(run, new_scans, tmp_path, capsys):
    from logosp.cli.run import job_main

    out = tmp_path / "o"
    for extra, expected in (
            (["--checkpoint", tmp_path / "nope.pt"], f"{tmp_path / 'nope.pt'}: checkpoint not found"),
            (["--checkpoint", run["checkpoint"], "--classes", 5],
             "--classes 5: the checkpoint"),
            (["--matching", tmp_path / "m.json"], "--matching: only with --checkpoint")):
        rc = job_main("scans", [str(a) for a in ["--root", new_scans, "--out", out, *extra]])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and expected in err[0], (rc, err)
    assert not out.exists()


def test_a_scene_that_fails_is_reported_and_the_others_finish(run, tmp_path, capsys):
    store = tmp_path / "store"
    shutil.copytree(run["store"], store)
    shard = store / "scenes" / "room_0001" / "points.parquet"
    shard.write_bytes(shard.read_bytes()[:100])  # truncated
    out = tmp_path / "pred"
    args = ["predict", str(run["checkpoint"]), "--store", str(store), "--out", str(out),
            "--workers", "0", "--no-ply"]
    assert main(args) == 1
    captured = capsys.readouterr()
    assert "1 scene(s) failed (allowed: 0)" in captured.err
    (fail,) = json.loads((out / "failures.json").read_text())
    assert fail["scene"] == "room_0001" and fail["stage"] == "predict"
    assert fail["file"] == str(shard) and "CorruptFileError" in fail["error"]
    assert sorted(_labels(out)) == sorted(set(run["expected"]) - {"room_0001"})
    # Within --max-failed the status is 0; the finished scenes are not redone.
    assert main([*args, "--max-failed", "1"]) == 0
    assert "(0 predicted, 3 already done, 1 failed)" in capsys.readouterr().out
