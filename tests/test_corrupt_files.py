"""Property-based: every file a reader opens, truncated or corrupted at a random offset,
ends in a one-line logosp error naming a file of the dataset, or in a valid scene of the
declared shapes -- never another exception type, a hang, or a silently wrong shape.

Each format's fixture is a small dataset in its published layout, built from the real
samples in ``../shared/data`` (cut to a few thousand points and small images so each example
reads in milliseconds). Each example copies it, damages one file (truncate, overwrite bytes,
insert bytes, empty it, or replace it with random bytes) and reads every scene.
``LOGOSP_FUZZ_EXAMPLES`` raises the number of examples per format (default 40).
"""

from __future__ import annotations

import collections
import os
import pickle
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
from conftest import require_module

hypothesis = require_module("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from logosp.data.readers import get_reader  # noqa: E402
from logosp.data.scene import Frame, Scene  # noqa: E402
from logosp.data.store import SceneStore  # noqa: E402
from logosp.exceptions import LogospError  # noqa: E402
from logosp.testing import layouts  # noqa: E402

N_EXAMPLES = int(os.environ.get("LOGOSP_FUZZ_EXAMPLES", "40"))
SCENE = "scene0000_00"
N_PTS = 2000
FUZZ = settings(max_examples=N_EXAMPLES, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang("reader did not finish within 20 s")


def _small_image(path, size=(64, 48)):
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB").resize(size, Image.BILINEAR))


# ----------------------------------------------------------------------- the datasets
def _scannet_toolkit(shared, root):
    src = shared / "scannet" / SCENE
    d = root / SCENE
    (d / "color").mkdir(parents=True)
    vert = np.load(src / "vert.npy")[:N_PTS]
    np.save(d / "vert.npy", vert)
    np.save(d / "sem_label_nyu40.npy", np.load(src / "sem_label_nyu40.npy")[:N_PTS])
    with open(src / "scannet_infos.pkl", "rb") as fh:
        infos = pickle.load(fh)
    info = infos[0]
    k = np.asarray(info["intrinsics"], np.float64).copy()
    k[0] *= 64 / 1296
    k[1] *= 48 / 968
    info["intrinsics"] = k
    info["img_paths"] = info["img_paths"][:2]
    info["extrinsics"] = info["extrinsics"][:2]
    for p in info["img_paths"]:
        from PIL import Image

        Image.fromarray(_small_image(src / "color" / Path(p).name)).save(
            d / "color" / Path(p).name, quality=90)
    with open(d / "scannet_infos.pkl", "wb") as fh:
        pickle.dump([info], fh, protocol=2)
    return (lambda r: get_reader("scannet", r, "toolkit")), True


def _scannet_raw(shared, root):
    src = shared / "scannet" / SCENE
    with open(src / "scannet_infos.pkl", "rb") as fh:
        info = pickle.load(fh)[0]
    vert = np.load(src / "vert.npy")[:N_PTS]
    align = np.asarray(info["annos"]["axis_align_matrix"], np.float64)
    inv = np.linalg.inv(align)
    raw = (vert[:, :3].astype(np.float64) @ inv[:3, :3].T + inv[:3, 3]).astype(np.float32)
    k = np.asarray(info["intrinsics"], np.float64)[:3, :3].copy()
    k[0] *= 64 / 1296
    k[1] *= 48 / 968
    pose = np.asarray(info["extrinsics"][0], np.float64)
    image = _small_image(src / "color" / Path(info["img_paths"][0]).name)
    depth = layouts.render_depth(raw, pose, k, 64, 48)
    layouts.write_scannet_raw_scene(
        root, SCENE, xyz=raw, rgb=np.round(vert[:, 3:6]).astype(np.uint8),
        nyu40=np.load(src / "sem_label_nyu40.npy")[:N_PTS],
        instances=np.load(src / "ins_label.npy")[:N_PTS],
        label_map_file=shared / "scannet" / "scannetv2-labels.combined.tsv", axis_align=align,
        frames=[("0", image, pose, depth)], intrinsic_color=k, intrinsic_depth=k)
    return (lambda r: get_reader("scannet", r, "raw", frame_stride=1, align_axes=True)), True


def _kitti_points(shared):
    d = shared / "semantickitti" / "sequences" / "08"
    pts = np.load(d / "000700_points.npy")[:N_PTS]
    learn = np.load(d / "000700_labels.npy").reshape(-1)[:N_PTS]
    return pts, learn


def _kitti_raw(shared, root):
    pts, learn = _kitti_points(shared)
    inv = {v: k for k, v in sorted(layouts_learning_map().items(), reverse=True)}
    raw = np.array([inv.get(int(c), 0) for c in learn], np.uint32) | (np.uint32(3) << 16)
    seq = root / "sequences" / "08"
    (seq / "velodyne").mkdir(parents=True)
    (seq / "labels").mkdir()
    rem = np.linspace(0, 1, len(pts), dtype=np.float32)[:, None]
    np.concatenate([pts, rem], axis=1).astype(np.float32).tofile(seq / "velodyne" / "000700.bin")
    raw.tofile(seq / "labels" / "000700.label")
    return (lambda r: get_reader("semantickitti", r, "raw")), True


def layouts_learning_map():
    from logosp.data.semantickitti import SEMANTICKITTI_LEARNING_MAP

    return SEMANTICKITTI_LEARNING_MAP


def _kitti_npy(shared, root):
    pts, learn = _kitti_points(shared)
    seq = root / "sequences" / "08"
    seq.mkdir(parents=True)
    np.save(seq / "000700_points.npy", pts)
    np.save(seq / "000700_labels.npy", learn.reshape(-1, 1))
    return (lambda r: get_reader("semantickitti", r, "npy")), True


def _nuscenes_info(shared, root):
    src = shared / "nuscenes_demo"
    pkl = next(src.glob("*.pkl"))
    with open(pkl, "rb") as fh:
        obj = pickle.load(fh)
    e = obj["data_list"][0]
    pts = np.fromfile(src / e["lidar_points"]["lidar_path"], np.float32).reshape(-1, 5)[:N_PTS]
    pts.tofile(root / e["lidar_points"]["lidar_path"])
    cam = e["images"]["CAM_FRONT"]
    from PIL import Image

    with Image.open(src / cam["img_path"]) as im:
        w, h = im.size
    Image.fromarray(_small_image(src / cam["img_path"], (64, 36))).save(root / cam["img_path"])
    k = np.asarray(cam["cam2img"], np.float64).copy()
    k[0] *= 64 / w
    k[1] *= 36 / h
    cam["cam2img"] = k.tolist()
    e["images"] = {"CAM_FRONT": cam}
    with open(root / pkl.name, "wb") as fh:
        pickle.dump(obj, fh, protocol=4)
    return (lambda r: get_reader("nuscenes", r, "info")), False


def _nuscenes_raw(shared, root):
    src = shared / "nuscenes_demo"
    with open(next(src.glob("*.pkl")), "rb") as fh:
        e = pickle.load(fh)["data_list"][0]
    pts = np.fromfile(src / e["lidar_points"]["lidar_path"], np.float32).reshape(-1, 5)[:N_PTS]
    cam = e["images"]["CAM_FRONT"]
    from PIL import Image

    with Image.open(src / cam["img_path"]) as im:
        w, h = im.size
    k = np.asarray(cam["cam2img"], np.float64)[:3, :3].copy()
    k[0] *= 64 / w
    k[1] *= 36 / h
    ego = np.asarray(e["ego2global"])
    lab = np.where(pts[:, 2] < -1.5, 24, 28).astype(np.uint8)
    layouts.write_nuscenes_raw(root, "v1.0-mini", [{
        "token": e["token"], "scene": "scene-0553", "timestamp": 1532402927647951,
        "lidar_name": e["lidar_points"]["lidar_path"], "points": pts, "lidarseg": lab,
        "lidar2ego": np.asarray(e["lidar_points"]["lidar2ego"]), "ego2global": ego,
        "cams": {"CAM_FRONT": {"name": cam["img_path"],
                               "image": _small_image(src / cam["img_path"], (64, 36)),
                               "intrinsics": k, "cam2ego": np.asarray(cam["cam2ego"]),
                               "ego2global": ego}}}])
    return (lambda r: get_reader("nuscenes", r, "raw")), True


def _s3dis(shared, root):
    pts, _ = _kitti_points(shared)  # any real geometry will do; classes from position
    xyz = (pts[:600] / 20.0).astype(np.float64)
    rgb = np.tile(np.array([[120, 130, 140]]), (len(xyz), 1))
    objs = [("chair", xyz[:300], rgb[:300]), ("table", xyz[300:], rgb[300:])]
    data = root / "s3dis"
    layouts.write_s3dis_room(data, 1, "office_1", objs, alignment_angle=0)
    frames = root / "2d3ds"
    image = _small_image(shared / "redwood_rgbd" / "color" / sorted(
        os.listdir(shared / "redwood_rgbd" / "color"))[0])
    k = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = xyz.mean(axis=0) - [0, 0, 3]
    layouts.write_2d3ds_frame(frames, "area_1", "office_1", "c0", 0, image=image, intrinsics=k,
                              cam_to_world=pose, depth=np.full((48, 64), 2.0))
    return (lambda r: get_reader("s3dis", r / "s3dis", "raw", frames_root=r / "2d3ds")), False


def _store(shared, root):
    pts, learn = _kitti_points(shared)
    image = _small_image(shared / "redwood_rgbd" / "color" / sorted(
        os.listdir(shared / "redwood_rgbd" / "color"))[0])
    frame = Frame(image=image, intrinsics=np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]),
                  cam_to_world=np.eye(4), depth=np.full((48, 64), 2.0, np.float32), name="f0")
    store = SceneStore(root / "store")
    store.write(Scene("s0", pts, np.zeros_like(pts, dtype=np.uint8), labels=learn.astype(np.int64) - 1,
                      frames=[frame], num_classes=19))
    store.write_array("s0", "superpoints", np.arange(len(pts)) // 10)
    return (lambda r: _StoreReader(r / "store")), True


class _StoreReader:
    """The store read the way the stages read it: scenes with frames, and their arrays."""

    def __init__(self, path):
        self.path = path

    def scene_ids(self, split="all"):
        return SceneStore(self.path, create=False).names()

    def read(self, name):
        store = SceneStore(self.path, create=False)
        scene = store.load(name, frames=True)
        sp = store.load_array(name, "superpoints")
        if sp.shape != (scene.n_points,):
            raise AssertionError(f"superpoints shape {sp.shape} silently wrong")
        return scene


FORMATS = {
    "scannet_toolkit": _scannet_toolkit,
    "scannet_raw": _scannet_raw,
    "semantickitti_raw": _kitti_raw,
    "semantickitti_npy": _kitti_npy,
    "nuscenes_info": _nuscenes_info,
    "nuscenes_raw": _nuscenes_raw,
    "s3dis_raw": _s3dis,
    "store_parquet": _store,
}


@pytest.fixture(scope="module", params=sorted(FORMATS))
def dataset(request, shared_data, tmp_path_factory):
    root = tmp_path_factory.mktemp(request.param)
    make, fixed_n = FORMATS[request.param](shared_data, root)
    reader = make(root)
    ids = reader.scene_ids("all")
    assert ids, f"{request.param}: fixture has no scenes"
    pristine = {i: reader.read(i) for i in ids}
    files = sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
    return _Fixture((request.param, root, make, fixed_n, pristine, files))


class _Fixture(tuple):
    """The dataset fixture, with a short repr for hypothesis' failure reports."""

    def __repr__(self):
        return f"<{self[0]} at {self[1]}>"


def _damage(path: Path, mode: str, where: float, data: bytes) -> None:
    raw = path.read_bytes()
    at = min(int(where * len(raw)), len(raw))
    if mode == "truncate":
        out = raw[:at]
    elif mode == "overwrite":
        out = raw[:at] + data + raw[at + len(data):]
    elif mode == "insert":
        out = raw[:at] + data + raw[at:]
    elif mode == "empty":
        out = b""
    else:  # garbage: random bytes of about the same size
        out = (data * (len(raw) // max(len(data), 1) + 1))[:max(len(raw), 1)]
    path.write_bytes(out)


def _check_scene(scene, ref: Scene, fixed_n: bool, fmt: str):
    assert isinstance(scene, Scene)
    n = scene.n_points
    assert scene.xyz.shape == (n, 3) and scene.xyz.dtype == np.float32
    assert np.isfinite(scene.xyz).all()
    assert scene.rgb.shape == (n, 3) and scene.rgb.dtype == np.uint8
    if scene.labels is not None:
        assert scene.labels.shape == (n,) and scene.labels.dtype == np.int64
    if fixed_n:
        # A second file fixes the point count (labels, segments, a marker): a changed
        # count would be a silently wrong scene.
        assert n == ref.n_points, f"{fmt}: {n} points read, {ref.n_points} written"
    for f in scene.frames:
        assert isinstance(f, Frame) and f.image.ndim == 3 and f.image.shape[2] == 3
        assert np.isfinite(f.cam_to_world).all() and np.isfinite(f.intrinsics).all()


def _taken_branches(example_fn) -> collections.Counter:
    """Run ``example_fn(data)`` over the fuzz examples; count the branch each one returned.

    A fuzz test that only ever met errors would pass without checking a single scene that
    was read back, and one that never met an error would not be testing damage at all: the
    counts let the test assert that both branches were taken.
    """
    taken = collections.Counter()

    @FUZZ
    @given(data=st.data())
    def run(data):
        taken[example_fn(data)] += 1

    run()
    return taken


def test_damaged_file_fails_clearly_or_reads_valid(dataset, tmp_path_factory):
    taken = _taken_branches(lambda data: _damaged_dataset_example(dataset, tmp_path_factory,
                                                                  data))
    assert taken["error"] > 0 and taken["valid"] > 0, (dataset[0], dict(taken))


def _damaged_dataset_example(dataset, tmp_path_factory, data) -> str:
    """One example: damage one file of the dataset and read every scene.

    Returns
    -------
    str
        ``"error"`` when reading ended in a clear logosp error, ``"valid"`` when every scene
        read back passed :func:`_check_scene`.
    """
    fmt, root0, make, fixed_n, pristine, files = dataset
    rel = data.draw(st.sampled_from(files), label="file")
    mode = data.draw(st.sampled_from(["truncate", "overwrite", "insert", "empty", "garbage"]),
                     label="mode")
    where = data.draw(st.floats(0.0, 1.0), label="offset")
    junk = data.draw(st.binary(min_size=1, max_size=24), label="bytes")
    root = tmp_path_factory.mktemp("damaged")
    shutil.rmtree(root)
    shutil.copytree(root0, root)
    _damage(root / rel, mode, where, junk)
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(20)
    try:
        reader = make(root)
        ids = reader.scene_ids("all")
        scenes = {i: reader.read(i) for i in ids}
    except LogospError as exc:
        msg = str(exc)
        assert "\n" not in msg.strip(), f"{fmt} {rel} {mode}: error spans lines: {msg!r}"
        assert str(root) in msg, f"{fmt} {rel} {mode}: error names no file: {msg!r}"
        return "error"
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    for i, s in scenes.items():
        _check_scene(s, pristine.get(i, next(iter(pristine.values()))), fixed_n, fmt)
    shutil.rmtree(root, ignore_errors=True)
    return "valid"


# -------------------------------------------------------------- targeted bad-input classes
# Every published layout; not the store, whose shards are written from validated scenes
# (damage to them: the fuzz test above).
@pytest.mark.parametrize("dataset", [f for f in sorted(FORMATS) if f != "store_parquet"],
                         indirect=True)
def test_nan_coordinates_name_the_file(dataset, tmp_path):
    """NaN/inf coordinates written into the points file are refused, naming it."""
    fmt, root0, make, *_ = dataset
    root = tmp_path / "d"
    shutil.copytree(root0, root)
    if fmt == "scannet_raw":
        from logosp.data.io import read_ply_vertices

        target = next(root.rglob("*_vh_clean_2.ply"))
        xyz, rgb = read_ply_vertices(target)
        xyz[5, 1] = np.nan
        layouts.write_ply(target, xyz, rgb)
    elif fmt == "s3dis_raw":
        target = next(root.rglob("Annotations/chair_1.txt"))
        lines = target.read_text().splitlines()
        lines[3] = "nan 0.5 0.5 10 20 30"
        target.write_text("\n".join(lines) + "\n")
    else:
        target = next(p for p in root.rglob("*")
                      if p.name.endswith(("vert.npy", "_points.npy", ".bin"))
                      and "label" not in p.name and "lidarseg" not in p.name)
        if target.suffix == ".npy":
            a = np.load(target)
            a[5, 0] = np.nan
            np.save(target, a)
        else:
            a = np.fromfile(target, np.float32)
            a[0] = np.inf
            a.tofile(target)
    reader = make(root)
    with pytest.raises(LogospError, match="NaN/inf") as err:
        for i in reader.scene_ids("all"):
            reader.read(i)
    assert str(target) in str(err.value)


def test_all_invalid_poses_keep_scene_without_frames(shared_data, tmp_path, caplog):
    """ScanNet marks lost tracking with -inf poses: a scene whose poses are all invalid is
    kept without frames, with a warning naming the infos file."""
    _scannet_toolkit(shared_data, tmp_path)
    pkl = tmp_path / SCENE / "scannet_infos.pkl"
    with open(pkl, "rb") as fh:
        infos = pickle.load(fh)
    infos[0]["extrinsics"] = [np.full((4, 4), -np.inf) for _ in infos[0]["extrinsics"]]
    with open(pkl, "wb") as fh:
        pickle.dump(infos, fh)
    with caplog.at_level("WARNING", logger="logosp.data"):
        scene = get_reader("scannet", tmp_path, "toolkit").read(SCENE)
    assert scene.frames == [] and scene.n_points == N_PTS
    assert any("all 2 poses" in r.getMessage() and str(pkl) in r.getMessage()
               for r in caplog.records)


def test_all_invalid_poses_raw_layout(shared_data, tmp_path, caplog):
    reader = _scannet_raw(shared_data, tmp_path)[0](tmp_path)
    for p in (tmp_path / "scans" / SCENE / "pose").iterdir():
        p.write_text(" ".join(["-inf"] * 16))
    with caplog.at_level("WARNING", logger="logosp.data"):
        scene = reader.read(SCENE)
    assert scene.frames == [] and any("kept without frames" in r.getMessage()
                                      for r in caplog.records)


def test_png_depth_of_wrong_kind(shared_data, tmp_path):
    """An 8-bit 'depth' PNG would give wrong metres silently: refused, naming the file."""
    reader = _scannet_raw(shared_data, tmp_path)[0](tmp_path)
    from PIL import Image

    d = tmp_path / "scans" / SCENE / "depth" / "0.png"
    Image.fromarray(np.zeros((48, 64), np.uint8)).save(d)
    with pytest.raises(LogospError, match="16-bit") as err:
        reader.read(SCENE)
    assert str(d) in str(err.value)
    layouts.write_png_uint16(d, np.zeros((48, 64), np.uint16))
    assert reader.read(SCENE).frames[0].depth.max() == 0


def test_scene_without_frames_does_not_abort_features(shared_data, tmp_path, capsys):
    """The scene whose poses are all invalid goes through ``logosp prepare`` and
    ``logosp features`` next to a normal one: its points are unseen, nothing fails."""
    from logosp.cli import main

    root = tmp_path / "data"
    _scannet_toolkit(shared_data, root)
    shutil.copytree(root / SCENE, root / "scene0000_01")
    pkl = root / "scene0000_01" / "scannet_infos.pkl"
    with open(pkl, "rb") as fh:
        infos = pickle.load(fh)
    infos[0]["extrinsics"] = [np.full((4, 4), -np.inf) for _ in infos[0]["extrinsics"]]
    infos[0]["point_cloud"]["lidar_idx"] = "scene0000_01"
    with open(pkl, "wb") as fh:
        pickle.dump(infos, fh)
    store = tmp_path / "store"
    assert main(["prepare", "scannet", "--root", str(root), "--out", str(store), "--no-ray"]) == 0
    st_ = SceneStore(store, create=False)
    assert st_.info("scene0000_01")["n_frames"] == 0 and st_.info(SCENE)["n_frames"] == 2
    capsys.readouterr()
    rc = main(["features", "scannet", "--store", str(store), "--encoder", "handcrafted",
               "--no-ray"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "1 scene(s) have no frames" in err and "scene0000_01" in err
    assert not st_.load_array("scene0000_01", "feature_mask").any()
    assert st_.array_shape(SCENE, "features")[0][0] == N_PTS


@pytest.mark.parametrize("name,array,match", [
    ("vert.npy", np.zeros((N_PTS, 3), np.float32), r"expected \(N, >= 6\)"),
    ("vert.npy", np.zeros(N_PTS, np.float32), r"expected \(N, >= 6\)"),
    ("vert.npy", np.array([["a"] * 6] * N_PTS), "dtype <U1"),
    ("vert.npy", np.array([[1 + 2j] * 6] * N_PTS), "dtype complex128"),
    ("sem_label_nyu40.npy", np.zeros(N_PTS, np.float32), "dtype float32"),
    ("sem_label_nyu40.npy", np.zeros(N_PTS - 1, np.uint32), "1999 labels for 2000"),
    ("sem_label_nyu40.npy", np.zeros((2, N_PTS, 1), np.uint32), "expected 1-D or 2-D"),
    ("sem_label_nyu40.npy", np.array([{"a": 1}] * N_PTS, dtype=object), "Python objects"),
])
def test_wrong_shapes_and_dtypes(shared_data, tmp_path, name, array, match):
    make, _ = _scannet_toolkit(shared_data, tmp_path)
    target = tmp_path / SCENE / name
    np.save(target, array, allow_pickle=True)
    with pytest.raises(LogospError, match=match) as err:
        make(tmp_path).read(SCENE)
    assert str(target) in str(err.value)


# ------------------------------------------------------- your own scans: PLY/PCD/LAS/npy
@pytest.fixture(scope="module")
def clouds(shared_data, tmp_path_factory):
    """One real ScanNet room cut to 2000 points, in every format ``read_point_cloud`` reads."""
    laspy = require_module("laspy")
    pypcd4 = require_module("pypcd4")
    vert = np.load(shared_data / "scannet" / SCENE / "vert.npy")[:N_PTS]
    xyz, rgb = vert[:, :3].astype(np.float64), np.round(vert[:, 3:6]).astype(np.uint8)
    root = tmp_path_factory.mktemp("clouds")
    layouts.write_ply(root / "a.ply", xyz, rgb)
    layouts.write_ply(root / "ascii.ply", xyz, rgb, binary=False)
    np.save(root / "a.npy", np.column_stack([xyz, rgb]).astype(np.float32))
    hdr = laspy.LasHeader(point_format=3, version="1.2")
    hdr.scales = np.array([0.001, 0.001, 0.001])
    hdr.offsets = np.zeros(3)
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = xyz.T
    las.red, las.green, las.blue = (rgb.astype(np.uint16) * 257).T
    las.write(str(root / "a.las"))
    packed = pypcd4.PointCloud.encode_rgb(rgb)
    pc = pypcd4.PointCloud.from_xyzrgb_points(np.column_stack([xyz.astype(np.float32), packed]))
    for enc in ("binary", "binary_compressed", "ascii"):
        pc.save(root / f"{enc}.pcd", encoding=pypcd4.Encoding(enc))
    return root, sorted(p.name for p in root.iterdir())


def test_damaged_point_cloud_fails_clearly_or_reads_valid(clouds, tmp_path_factory):
    taken = _taken_branches(lambda data: _damaged_cloud_example(clouds, tmp_path_factory, data))
    assert taken["error"] > 0 and taken["valid"] > 0, dict(taken)


def _damaged_cloud_example(clouds, tmp_path_factory, data) -> str:
    """One example: damage one point-cloud file and read it.

    Returns
    -------
    str
        ``"error"`` for a clear logosp error, ``"valid"`` for a cloud of the declared shapes.
    """
    from logosp.data.clouds import read_point_cloud

    root0, names = clouds
    name = data.draw(st.sampled_from(names), label="file")
    mode = data.draw(st.sampled_from(["truncate", "overwrite", "insert", "empty", "garbage"]),
                     label="mode")
    where = data.draw(st.floats(0.0, 1.0), label="offset")
    junk = data.draw(st.binary(min_size=1, max_size=24), label="bytes")
    d = tmp_path_factory.mktemp("cloud")
    path = d / name
    shutil.copy(root0 / name, path)
    _damage(path, mode, where, junk)
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(20)
    try:
        cloud = read_point_cloud(path)
    except LogospError as exc:
        msg = str(exc)
        assert "\n" not in msg.strip(), f"{name} {mode}: error spans lines: {msg!r}"
        assert str(path) in msg, f"{name} {mode}: error names no file: {msg!r}"
        return "error"
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    n = cloud.xyz.shape[0]
    # NaN/inf coordinates are allowed here (organised PCDs mark missing returns so; the
    # scans reader leaves them out of the scene).
    assert cloud.xyz.shape == (n, 3) and cloud.xyz.dtype == np.float64, name
    if name.endswith((".las", ".npy", ".pcd", ".ply")):
        assert n == N_PTS, f"{name} {mode}: {n} points read, {N_PTS} written"
    if cloud.rgb is not None:
        assert cloud.rgb.shape == (n, 3) and cloud.rgb.dtype == np.uint8
    return "valid"
