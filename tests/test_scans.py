"""Your own scans: cloud readers (PLY, PCD ascii/binary/compressed, LAS, LAZ, npy), the frame
layout (Open3D trajectory log and intrinsics), and ``jobs/scans.py`` end to end.

The scans folder is built at test time from ``../shared/data``: a cloud fused from the
Redwood RGB-D frames (with those frames, in Open3D's layout), and a LAS and a PCD written
from the ScanNet sample, subsampled to keep the run short.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import require_module

from logosp.data.clouds import read_point_cloud, write_labelled_ply
from logosp.data.readers import get_reader
from logosp.data.scans import ScansReader, read_pinhole_intrinsic, read_trajectory_log
from logosp.exceptions import CorruptFileError, InputError

REPO = Path(__file__).resolve().parents[1]

laspy = require_module("laspy")
pypcd4 = require_module("pypcd4")

#: Tiny schedule: 1 distillation epoch, 2 rounds of 1 epoch.
TINY = ["distill.epochs=1", "segment.epochs=2", "growing.rounds=2", "growing.epochs_per_round=1",
        "growing.m_first=16", "growing.m_last=12", "grouper.n_groups=10",
        "projection.input_size=112x154", "distill.batch_size=2", "segment.batch_size=2"]


# ------------------------------------------------------------------------ fixture data
def _fuse_redwood(src: Path, voxel: float = 0.04):
    """Back-project every Redwood depth frame with its pose; one point per voxel."""
    from logosp.data.io import read_image, read_png_uint16

    poses = read_trajectory_log(src / "trajectory.log")
    k, _ = read_pinhole_intrinsic(src / "camera_primesense.json")
    pts, cols = [], []
    for i, pose in enumerate(poses):
        d = read_png_uint16(src / "depth" / f"{i:05d}.png").astype(np.float64) / 1000.0
        im = read_image(src / "color" / f"{i:05d}.jpg")
        v, u = np.nonzero(d > 0)
        z = d[v, u]
        cam = np.stack([(u - k[0, 2]) * z / k[0, 0], (v - k[1, 2]) * z / k[1, 1], z,
                        np.ones_like(z)], axis=1)
        pts.append((cam @ pose.T)[:, :3])
        cols.append(im[v, u])
    p, c = np.concatenate(pts), np.concatenate(cols)
    v = np.floor(p / voxel).astype(np.int64)
    v -= v.min(axis=0)
    key = (v[:, 0] * (v[:, 1].max() + 1) + v[:, 1]) * (v[:, 2].max() + 1) + v[:, 2]
    _, first = np.unique(key, return_index=True)
    first.sort()
    return p[first], c[first]


def write_las(path: Path, xyz, rgb=None, intensity=None, *, offset=(0.0, 0.0, 0.0)):
    hdr = laspy.LasHeader(point_format=3 if rgb is not None else 1, version="1.2")
    hdr.offsets = np.asarray(offset, dtype=np.float64)
    hdr.scales = np.array([0.001, 0.001, 0.001])
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if rgb is not None:
        # 16-bit colours, as the LAS spec asks.
        las.red, las.green, las.blue = (rgb.astype(np.uint16) * 257).T
    if intensity is not None:
        las.intensity = intensity
    las.write(str(path))


def write_pcd(path: Path, xyz, rgb, encoding="binary_compressed"):
    from pypcd4 import Encoding, PointCloud

    packed = PointCloud.encode_rgb(rgb)
    pc = PointCloud.from_xyzrgb_points(np.column_stack([xyz.astype(np.float32), packed]))
    pc.save(path, encoding=Encoding(encoding))


def write_pcd_ascii_pcl(path: Path, xyz, rgb):
    """An ascii PCD as PCL writes it: the packed colour as an unsigned integer."""
    packed = (rgb[:, 0].astype(np.uint32) << 16) | (rgb[:, 1].astype(np.uint32) << 8) | rgb[:, 2]
    lines = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", "FIELDS x y z rgb",
             "SIZE 4 4 4 4", "TYPE F F F F", "COUNT 1 1 1 1", f"WIDTH {len(xyz)}", "HEIGHT 1",
             "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {len(xyz)}", "DATA ascii"]
    lines += [f"{x:.6f}  {y:.6f} {z:.6f} {int(c)}" for (x, y, z), c in zip(xyz, packed)]
    path.write_text("\n".join(lines) + "\n")


def _scannet20(nyu40: np.ndarray) -> np.ndarray:
    from logosp.data.classes import SCANNET_NYU40_IDS

    lut = np.full(41, -1, np.int64)
    lut[list(SCANNET_NYU40_IDS)] = np.arange(len(SCANNET_NYU40_IDS))
    return lut[np.clip(nyu40.astype(np.int64), 0, 40)]


def _copy_frames(src: Path, dst: Path, intrinsic: str = "camera_primesense.json") -> None:
    shutil.copytree(src / "color", dst / "color")
    shutil.copytree(src / "depth", dst / "depth")
    shutil.copy(src / "trajectory.log", dst / "trajectory.log")
    shutil.copy(src / intrinsic, dst / "intrinsic.json")
    for p in dst.rglob("*"):
        p.chmod(0o644 if p.is_file() else 0o755)
    dst.chmod(0o755)


@pytest.fixture(scope="session")
def scans_src(shared_data, tmp_path_factory):
    """The three good scans: ``room`` (fused Redwood PLY + frames), ``office_las`` (LAS with
    labels) and ``office_pcd`` (binary-compressed PCD)."""
    root = tmp_path_factory.mktemp("scans_src")
    xyz, rgb = _fuse_redwood(shared_data / "redwood_rgbd")
    write_labelled_ply(root / "room.ply", xyz, rgb, np.zeros(len(xyz), np.int64))
    _copy_frames(shared_data / "redwood_rgbd", root / "room")
    vert = np.load(shared_data / "scannet" / "scene0000_00" / "vert.npy")
    nyu = np.load(shared_data / "scannet" / "scene0000_00" / "sem_label_nyu40.npy")
    a = vert[::12]
    write_las(root / "office_las.las", a[:, :3].astype(np.float64), a[:, 3:6].astype(np.uint8))
    np.save(root / "office_las.labels.npy", _scannet20(nyu[::12]))
    b = vert[6::12]
    write_pcd(root / "office_pcd.pcd", b[:, :3], b[:, 3:6].astype(np.uint8))
    return root


# --------------------------------------------------------------------------- readers
def test_every_format_reads_the_same_points(tmp_path, shared_data):
    vert = np.load(shared_data / "scannet" / "scene0000_00" / "vert.npy")[::40]
    xyz, rgb = vert[:, :3].astype(np.float64), vert[:, 3:6].astype(np.uint8)
    write_las(tmp_path / "a.las", xyz, rgb)
    write_las(tmp_path / "a.laz", xyz, rgb)
    for enc in ("binary", "binary_compressed"):
        write_pcd(tmp_path / f"{enc}.pcd", xyz, rgb, enc)
    write_pcd_ascii_pcl(tmp_path / "pcl_ascii.pcd", xyz, rgb)
    write_labelled_ply(tmp_path / "a.ply", xyz, rgb, np.zeros(len(xyz), int))
    np.save(tmp_path / "a.npy", np.c_[xyz, rgb].astype(np.float32))
    for name in ("a.las", "a.laz", "binary.pcd", "binary_compressed.pcd", "pcl_ascii.pcd",
                 "a.ply", "a.npy"):
        c = read_point_cloud(tmp_path / name)
        assert c.n_points == len(xyz), name
        np.testing.assert_allclose(c.xyz, xyz, atol=2e-3 if name.startswith("a.la") else 1e-5,
                                   err_msg=name)
        np.testing.assert_array_equal(c.rgb, rgb, err_msg=name)


def test_pcd_ascii_open3d_float_colours_and_intensity(tmp_path):
    """Open3D writes the packed colour's float; an intensity-only cloud becomes grey."""
    bits = np.array([0x00FF8000], dtype=np.uint32).view(np.float32)[0]
    (tmp_path / "o3d.pcd").write_text(
        "VERSION .7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 1\n"
        f"HEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3 {bits:.10e}\n")
    assert read_point_cloud(tmp_path / "o3d.pcd").rgb.tolist() == [[255, 128, 0]]
    (tmp_path / "i.pcd").write_text(
        "VERSION .7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        "WIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA ascii\n0 0 0 nan\n1\t0 0 5\n2 0 0 10\n")
    c = read_point_cloud(tmp_path / "i.pcd")
    assert c.rgb is None and np.isnan(c.intensity[0]) and c.intensity[2] == 10


@pytest.mark.parametrize("module, suffix", [("laspy", ".laz"), ("pypcd4", ".pcd")])
def test_missing_optional_reader_names_the_extra(tmp_path, monkeypatch, module, suffix):
    path = tmp_path / f"a{suffix}"
    if suffix == ".pcd":
        write_pcd(path, np.zeros((3, 3)), np.zeros((3, 3), np.uint8), "binary")
    else:
        write_las(path, np.zeros((3, 3)))
    monkeypatch.setitem(sys.modules, module, None)  # as if not installed
    with pytest.raises(InputError, match=r'a\.(laz|pcd): reading .* needs .*pip install '
                                         r'"logosp\[scans\]"'):
        read_point_cloud(path)


def test_reader_layout_labels_and_nan_points(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.random((50, 3)).astype(np.float32)
    xyz[3] = np.nan
    np.save(tmp_path / "s.npy", np.c_[xyz, rng.random(50)])  # xyz + intensity
    np.save(tmp_path / "s.labels.npy", np.arange(50) % 3)
    r = get_reader("scans", tmp_path, num_classes=3)
    assert isinstance(r, ScansReader) and r.scene_ids() == ["s"]
    s = r.read("s")
    assert s.n_points == 49 and s.frames == [] and s.labels.tolist()[:4] == [0, 1, 2, 1]
    assert len(set(s.rgb[:, 0])) > 10  # grey from intensity
    with pytest.raises(CorruptFileError, match=r"s\.labels\.npy: label 2 is not below"):
        get_reader("scans", tmp_path, num_classes=2).read("s")
    with pytest.raises(InputError, match=r"s\.labels\.npy: labels need the number of classes"):
        get_reader("scans", tmp_path).read("s")
    far = xyz[:10].astype(np.float64) + np.array([500000.0, 4e6, 10.0])
    np.save(tmp_path / "far.npy", far)
    assert np.abs(r.read("far").xyz).max() < 100 and r.offset("far")[0] == 500000.0
    # Outputs keep the file's coordinates: far clouds are written in double precision.
    write_labelled_ply(tmp_path / "far.ply", far, np.zeros((10, 3), np.uint8), np.arange(10))
    back = read_point_cloud(tmp_path / "far.ply").xyz
    np.testing.assert_array_equal(back[np.isfinite(back)], far[np.isfinite(far)])


def test_intrinsics_in_another_format_and_short_trajectory(scans_src, tmp_path):
    shutil.copytree(scans_src / "room", tmp_path / "room")
    (tmp_path / "room" / "intrinsic.json").write_text(json.dumps({"fx": 525, "fy": 525}))
    with pytest.raises(CorruptFileError, match=r"intrinsic\.json: not an Open3D Pinhole"):
        read_pinhole_intrinsic(tmp_path / "room" / "intrinsic.json")
    log = (tmp_path / "room" / "trajectory.log").read_text().splitlines()
    (tmp_path / "room" / "trajectory.log").write_text("\n".join(log[:-5]) + "\n")
    shutil.copy(scans_src / "room.ply", tmp_path / "room.ply")
    with pytest.raises(CorruptFileError, match=r"trajectory\.log: 4 poses but 5 colour images"):
        ScansReader(tmp_path).read("room")


def test_frames_project_onto_the_fused_cloud(scans_src):
    """The frames read back with their poses see the cloud fused from them: the colour
    projected from the frames matches the cloud's own colour."""
    from logosp.features.projection import project_colors

    s = ScansReader(scans_src).read("room")
    assert len(s.frames) == 5 and s.frames[0].depth is not None
    res = project_colors(s.xyz, s.frames, border=10, depth_ratio=0.05).numpy()
    seen = res.n_views > 0
    assert seen.mean() > 0.9
    err = np.abs(res.features[seen] - s.rgb[seen].astype(np.float64)).mean()
    assert err < 12, err


# ------------------------------------------------------------------------------ the job
def _weights(tmp: Path) -> Path:
    import torch

    from logosp.features.dinov2 import ARCHS, DINOv2ViT, official_state_dict

    torch.manual_seed(0)
    path = tmp / "dinov2_vits14_pretrain.pth"
    torch.save(official_state_dict(DINOv2ViT(ARCHS["vits14"])), path)
    return path


def _run_job(args, tmp: Path) -> subprocess.CompletedProcess:
    """``python jobs/scans.py ...`` as a user runs it: on the cluster of ``$RAY_ADDRESS``
    when set (CI's head), else on a local Ray instance it starts."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, str(REPO / "jobs" / "scans.py"), *map(str, args)],
                          capture_output=True, text=True, env=env, timeout=900)


def _job_here(args) -> subprocess.CompletedProcess:
    """What ``jobs/scans.py`` runs (``logosp.cli.run.job_main("scans", ...)``) in this
    process (what a rerun or a second run needs to show, without another torch + Ray
    import); output captured like a subprocess's."""
    import contextlib
    import io

    from logosp.cli.run import job_main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = job_main("scans", [str(a) for a in args])
    return subprocess.CompletedProcess(args, rc, out.getvalue(), err.getvalue())


@pytest.fixture(scope="session")
def job_run(scans_src, tmp_path_factory):
    """``jobs/scans.py`` on the three good scans plus one of each bad input."""
    tmp = tmp_path_factory.mktemp("scans_job")
    root = tmp / "scans"
    shutil.copytree(scans_src, root)
    # Bad inputs, each its own scan:
    (root / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 9\n")
    shutil.copy(root / "room.ply", root / "short_traj.ply")
    _copy_frames(root / "room", root / "short_traj", "intrinsic.json")
    log = (root / "short_traj" / "trajectory.log").read_text().splitlines()
    (root / "short_traj" / "trajectory.log").write_text("\n".join(log[:-5]) + "\n")
    shutil.copy(root / "room.ply", root / "other_intrinsics.ply")
    _copy_frames(root / "room", root / "other_intrinsics", "intrinsic.json")
    (root / "other_intrinsics" / "intrinsic.json").write_text("525 0 319.5\n0 525 239.5\n0 0 1\n")
    np.save(root / "tiny.npy", np.random.default_rng(0).random((6, 3)).astype(np.float32))
    out = tmp / "out"
    # Per-scan stages as Ray tasks; training in the job's process (--train-workers 0): a Ray
    # Train group per phase costs ~20 s each to start on the shared 2-core machine.
    args = ["--root", root, "--out", out, "--classes", 20, "--weights", _weights(tmp),
            "--train-workers", 0, "--max-failed", 4, *sum((["--set", o] for o in TINY), [])]
    first = _run_job([*args, "--workers", 1], tmp)
    first_metrics = (json.loads((out / "metrics.json").read_text())
                     if first.returncode == 0 else None)
    # The rerun as a user runs it too: the same command in a new process.
    again = _run_job([*args, "--workers", 0], tmp)
    return {"root": root, "out": out, "first": first, "again": again,
            "first_metrics": first_metrics}


def test_job_segments_every_good_scan(job_run):
    r = job_run["first"]
    assert r.returncode == 0, r.stderr[-3000:] + r.stdout[-3000:]
    out, root = job_run["out"], job_run["root"]
    m = json.loads((out / "metrics.json").read_text())
    assert sorted(p.stem for p in (out / "pred").glob("*.npy")) == ["office_las", "office_pcd",
                                                                     "room"]
    # (metrics.json is the rerun's: the fixture resumes the job once it finished)
    pred = m["stages"]["predict"]
    assert pred["done"] + pred["skipped"] == 3 and pred["failed"] == 0
    assert m["n_train_scenes"] == 3
    assert m["distillation"] is True and m["stages"]["features"]["with_frames"] == ["room"]
    assert sorted(m["stages"]["features"]["without_frames"]) == ["office_las", "office_pcd"]
    for stage in ("prepare all", "features", "superpoints", "train", "evaluate", "predict",
                  "views"):
        assert stage in m["stages"], stage
    # One logosp view page per segmented scan, with the run's predictions in it.
    pages = sorted(p.name for p in (out / "views").glob("*.html"))
    assert pages == ["office_las.html", "office_pcd.html", "room.html"]
    assert "webgl2" in (out / "views" / "room.html").read_text()
    # Labels were given for office_las only: metrics over it.
    assert m["stages"]["evaluate"]["n_labelled"] == 1 and 0 <= m["mIoU"] <= 1
    from plyfile import PlyData

    for scan, src in (("room", "room.ply"), ("office_las", "office_las.las"),
                      ("office_pcd", "office_pcd.pcd")):
        cloud = read_point_cloud(root / src)
        lab = np.load(out / "pred" / f"{scan}.npy")
        assert lab.shape == (cloud.n_points,) and lab.min() >= 0 and lab.max() < 20
        v = PlyData.read(str(out / "pred" / f"{scan}.ply"))["vertex"].data
        assert len(v) == cloud.n_points
        np.testing.assert_array_equal(v["label"], lab)
        np.testing.assert_allclose(np.c_[v["x"], v["y"], v["z"]], cloud.xyz, atol=1e-5)
        np.testing.assert_array_equal(np.c_[v["red"], v["green"], v["blue"]], cloud.rgb)
    assert "train: 3 scenes, with distillation" in r.stdout


def test_each_bad_scan_is_skipped_with_a_one_line_reason(job_run):
    out, root = job_run["out"], job_run["root"]
    fails = {f["scene"]: f for f in json.loads((out / "failures.json").read_text())}
    assert sorted(fails) == ["broken", "other_intrinsics", "short_traj", "tiny"]
    assert fails["broken"]["stage"] == "prepare" and "broken.ply" in fails["broken"]["error"]
    assert "trajectory.log: 4 poses but 5 colour images" in fails["short_traj"]["error"]
    assert fails["short_traj"]["file"] == str(root / "short_traj" / "trajectory.log")
    assert "not an Open3D PinholeCameraIntrinsic JSON" in fails["other_intrinsics"]["error"]
    assert "fewer than a superpoint needs" in fails["tiny"]["error"]
    assert fails["tiny"]["file"] == str(root / "tiny.npy")
    for f in fails.values():
        assert "\n" not in f["error"]
        assert f"skipped scene {f['scene']}: " in job_run["first"].stdout


def test_job_rerun_resumes_and_needs_weights_only_with_frames(job_run, scans_src, tmp_path):
    r = job_run["again"]
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming at the end" in r.stdout
    assert "prepare all: 7 scenes: 0 done, 4 already done, 3 failed" in r.stdout
    # Nothing retrained: the rerun's metrics are the first run's.
    again = json.loads((job_run["out"] / "metrics.json").read_text())
    for key in ("OA", "mAcc", "mIoU", "per_class_iou", "run"):
        assert again[key] == job_run["first_metrics"][key], key
    # Frames but no --weights: refused before any work, naming the scan folder.
    r = _job_here(["--root", scans_src, "--out", tmp_path / "o", "--classes", 5])
    assert r.returncode == 2 and "--weights" in r.stderr and str(scans_src / "room") in r.stderr
    assert not (tmp_path / "o").exists()


def test_scans_without_frames_train_without_distillation(scans_src, tmp_path):
    root = tmp_path / "scans"
    root.mkdir()
    for f in ("office_las.las", "office_las.labels.npy", "office_pcd.pcd"):
        shutil.copy(scans_src / f, root / f)
    out = tmp_path / "out"
    r = _job_here(["--root", root, "--out", out, "--classes", 20, "--workers", 0,
                   "--train-workers", 0, *sum((["--set", o] for o in TINY), [])])
    assert r.returncode == 0, r.stderr[-3000:]
    assert "the network trains without distillation" in r.stdout
    m = json.loads((out / "metrics.json").read_text())
    assert m["distillation"] is False and m["encoder"] is None
    assert any("without distillation" in n for n in m["notes"])
    assert m["stages"]["features"]["without_frames"] == ["office_las", "office_pcd"]
    assert [p["phase"] for p in _history(m["run_dir"])] == ["segment"] * 2
    assert m["stages"]["evaluate"]["n_labelled"] == 1
    lab = np.load(out / "pred" / "office_pcd.npy")
    assert lab.shape == (read_point_cloud(root / "office_pcd.pcd").n_points,)


def _history(run_dir):
    import csv

    with open(Path(run_dir) / "history.csv") as fh:
        return list(csv.DictReader(fh))


def test_cli_prepare_and_the_rest_on_your_scans(scans_src, tmp_path, capsys):
    """``logosp prepare scans`` then features (frameless), superpoints, train, predict."""
    import yaml

    root = tmp_path / "scans"
    root.mkdir()
    for f in ("office_las.las", "office_las.labels.npy", "office_pcd.pcd"):
        shutil.copy(scans_src / f, root / f)
    env = {**os.environ, "PYTHONPATH": str(REPO)}

    def cli(*args):
        r = subprocess.run([sys.executable, "-m", "logosp", *map(str, args)], env=env,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, (args, r.stdout[-2000:], r.stderr[-2000:])
        return r.stdout

    store, run = tmp_path / "store", tmp_path / "run"
    out = cli("prepare", "scans", "--root", root, "--out", store, "--classes", 20, "--no-ray")
    assert "scenes: 2 (2 written" in out
    # The later stages run in-process through the same entry point (each subprocess costs
    # a full torch + Ray import).
    from logosp.cli import main as logosp_main

    def cli_here(*args):
        assert logosp_main([str(a) for a in args]) == 0, args

    cli_here("features", "scans", "--store", store, "--frameless", "auto", "--no-ray")
    assert "without frames (points)" in capsys.readouterr().out
    cli_here("superpoints", "--store", store, "--no-ray")
    cfg = {"preset": "scans-paper", "grouper": {"n_classes": 20, "n_groups": 10},
           "segment": {"epochs": 1, "batch_size": 2},
           "growing": {"rounds": 1, "epochs_per_round": 1, "m_first": 12, "m_last": 12},
           "run": {"store": str(store), "out": str(run), "workers": 0, "distill": False}}
    (tmp_path / "train.yaml").write_text(yaml.safe_dump(cfg))
    cli_here("train", tmp_path / "train.yaml")
    cli_here("predict", run / "checkpoint.pt", "--store", store, "--out", tmp_path / "pred",
             "--workers", 0)  # its default follows $RAY_ADDRESS
    lab = np.load(tmp_path / "pred" / "office_las.npy")
    assert lab.shape == (read_point_cloud(root / "office_las.las").n_points,)
