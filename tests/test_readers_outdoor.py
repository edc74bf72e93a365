"""SemanticKITTI and nuScenes readers: real samples in their shipped formats, and the
official raw layouts written from them."""

from __future__ import annotations

import json
import pickle
import shutil

import numpy as np
import pytest

from logosp.testing.layouts import write_nuscenes_raw
from logosp.data.classes import NUSCENES_CLASSES, SEMANTICKITTI_CLASSES
from logosp.data.nuscenes import (
    NUSCENES_CAMERAS,
    NUSCENES_CATEGORIES,
    NUSCENES_GENERAL_TO_16,
    NuScenesInfoReader,
    NuScenesReader,
    nuscenes_labels,
    nuscenes_split_scenes,
)
from logosp.data.semantickitti import (
    SEMANTICKITTI_LEARNING_MAP,
    SemanticKITTINpyReader,
    SemanticKITTIReader,
    semantickitti_labels,
)
from logosp.exceptions import CorruptFileError, InputError

KITTI_ID = "08_000700"


# ------------------------------------------------------------------------ SemanticKITTI
@pytest.fixture(scope="module")
def kitti(shared_data):
    return shared_data / "semantickitti"


def test_kitti_npy_sample(kitti):
    r = SemanticKITTINpyReader(kitti)
    assert r.scene_ids("val") == [KITTI_ID] and r.scene_ids("train") == []
    s = r.read(KITTI_ID)
    learn = np.load(kitti / "sequences/08/000700_labels.npy").reshape(-1)
    assert s.class_names == SEMANTICKITTI_CLASSES and s.n_points == 85962
    np.testing.assert_array_equal(np.bincount(s.labels + 1, minlength=20), np.bincount(learn, minlength=20))
    np.testing.assert_array_equal(s.xyz, np.load(kitti / "sequences/08/000700_points.npy"))
    # No remission in the npy export: the documented fill is zeros.
    assert not s.rgb.any()
    # The sample is mostly vegetation (learning id 15), then road (9) and terrain (17).
    top = [SEMANTICKITTI_CLASSES[c] for c in np.argsort(np.bincount(s.labels[s.labels >= 0]))[::-1][:3]]
    assert top == ["vegetation", "road", "terrain"]


def _inverse_learning_map():
    inv = {}
    for raw, learn in sorted(SEMANTICKITTI_LEARNING_MAP.items()):
        inv.setdefault(learn, raw)
    return inv


@pytest.fixture(scope="module")
def kitti_raw(kitti, tmp_path_factory):
    """The sample in the official layout: .bin with made-up remission, .label with raw ids
    (a moving-car id where the class allows it) and instance ids in the upper bits."""
    root = tmp_path_factory.mktemp("kitti_raw")
    pts = np.load(kitti / "sequences/08/000700_points.npy")
    learn = np.load(kitti / "sequences/08/000700_labels.npy").reshape(-1)
    rng = np.random.default_rng(0)
    remission = rng.random(len(pts)).astype(np.float32)
    inv = _inverse_learning_map()
    raw = np.array([inv[int(v)] for v in learn], dtype=np.uint32)
    raw[(learn == 1) & (np.arange(len(raw)) % 2 == 0)] = 252  # moving-car -> car
    raw |= (rng.integers(0, 50, len(raw)).astype(np.uint32) << 16)
    d = root / "sequences" / "08"
    (d / "velodyne").mkdir(parents=True)
    (d / "labels").mkdir()
    np.concatenate([pts, remission[:, None]], axis=1).astype(np.float32).tofile(d / "velodyne/000700.bin")
    raw.tofile(d / "labels/000700.label")
    return root, pts, learn, remission


def test_kitti_raw_roundtrip(kitti_raw):
    root, pts, learn, remission = kitti_raw
    r = SemanticKITTIReader(root)
    assert r.scene_ids("all") == [KITTI_ID]
    s = r.read(KITTI_ID)
    np.testing.assert_array_equal(s.xyz, pts)
    np.testing.assert_array_equal(s.labels, learn.astype(np.int64) - 1)
    np.testing.assert_array_equal(s.rgb[:, 0], np.round(remission * 255).astype(np.uint8))
    assert (s.rgb[:, 0] == s.rgb[:, 2]).all()


def test_kitti_raw_max_distance(kitti_raw):
    root, pts, learn, _ = kitti_raw
    s = SemanticKITTIReader(root, max_distance=20.0).read(KITTI_ID)
    far = np.linalg.norm(pts, axis=1) > 20.0
    assert far.any() and (s.labels[far] == -1).all()
    np.testing.assert_array_equal(s.labels[~far], learn[~far].astype(np.int64) - 1)


@pytest.fixture
def kitti_copy(kitti_raw, tmp_path):
    dst = tmp_path / "kitti"
    shutil.copytree(kitti_raw[0], dst)
    return dst / "sequences" / "08"


def test_kitti_truncated_bin(kitti_copy):
    p = kitti_copy / "velodyne/000700.bin"
    p.write_bytes(p.read_bytes()[:-6])
    with pytest.raises(CorruptFileError, match=r"000700\.bin: .*not a whole number of 4 x float32"):
        SemanticKITTIReader(kitti_copy.parents[1]).read(KITTI_ID)


def test_kitti_label_wrong_length(kitti_copy):
    p = kitti_copy / "labels/000700.label"
    p.write_bytes(p.read_bytes()[:-8])
    with pytest.raises(CorruptFileError, match=r"000700\.label: .* has 85960 rows, expected 85962"):
        SemanticKITTIReader(kitti_copy.parents[1]).read(KITTI_ID)


def test_kitti_label_outside_map(kitti_copy):
    p = kitti_copy / "labels/000700.label"
    raw = np.fromfile(p, np.uint32)
    raw[3] = 77
    raw.tofile(p)
    with pytest.raises(CorruptFileError, match=r"000700\.label: semantic ids \[77\]"):
        SemanticKITTIReader(kitti_copy.parents[1]).read(KITTI_ID)


def test_kitti_missing_label_file(kitti_copy):
    (kitti_copy / "labels/000700.label").unlink()
    with pytest.raises(InputError, match=r"000700\.label: missing"):
        SemanticKITTIReader(kitti_copy.parents[1]).read(KITTI_ID)


def test_kitti_empty_scan(kitti_copy):
    (kitti_copy / "velodyne/000700.bin").write_bytes(b"")
    with pytest.raises(CorruptFileError, match="empty scan"):
        SemanticKITTIReader(kitti_copy.parents[1]).read(KITTI_ID)


def test_kitti_learning_map_and_ids(tmp_path):
    assert semantickitti_labels(np.array([0, 1, 10, 60, 259, 81], np.uint32)).tolist() == [-1, -1, 0, 8, 4, 18]
    (tmp_path / "sequences").mkdir()
    with pytest.raises(InputError, match="sequence"):
        SemanticKITTIReader(tmp_path).scene_ids("bogus")
    with pytest.raises(InputError, match="'08_000700'"):
        SemanticKITTIReader(tmp_path).read("000700")
    with pytest.raises(InputError, match="sequences/"):
        SemanticKITTIReader(tmp_path / "nowhere")


# ----------------------------------------------------------------------------- nuScenes
@pytest.fixture(scope="module")
def nusc_demo(shared_data):
    d = shared_data / "nuscenes_demo"
    with open(next(d.glob("*.pkl")), "rb") as fh:
        info = pickle.load(fh)["data_list"][0]
    return d, info


def _points_in_view(scene, frame, border=5):
    wc = np.linalg.inv(frame.cam_to_world)
    p = scene.xyz.astype(np.float64) @ wc[:3, :3].T + wc[:3, 3]
    z = p[:, 2]
    uv = p[:, :2] / np.maximum(z, 1e-9)[:, None] @ frame.intrinsics[:2, :2].T + frame.intrinsics[:2, 2]
    return int(((z > 1) & (uv[:, 0] >= border) & (uv[:, 0] < frame.width - border)
                & (uv[:, 1] >= border) & (uv[:, 1] < frame.height - border)).sum())


def test_nuscenes_info_sample(nusc_demo):
    d, info = nusc_demo
    r = NuScenesInfoReader(d)
    assert r.scene_ids() == [info["token"]]
    s = r.read(info["token"])
    assert s.class_names == NUSCENES_CLASSES and s.labels is None
    pts = np.fromfile(d / info["lidar_points"]["lidar_path"], np.float32).reshape(-1, 5)
    np.testing.assert_array_equal(s.xyz, pts[:, :3])
    np.testing.assert_array_equal(s.rgb[:, 1], np.round(pts[:, 3]).astype(np.uint8))  # intensity grey
    assert [f.name for f in s.frames] == list(NUSCENES_CAMERAS)
    total = 0
    for f in s.frames:
        assert f.image.shape == (900, 1600, 3) and f.depth is None
        l2c = np.asarray(info["images"][f.name]["lidar2cam"])
        np.testing.assert_allclose(f.cam_to_world @ l2c, np.eye(4), atol=1e-9)
        n = _points_in_view(s, f)
        assert n > 1000  # every camera sees a good share of the sweep
        total += n
    # Six cameras cover the full circle: most points within 50 m are seen by some camera.
    assert total > 0.5 * (np.linalg.norm(pts[:, :3], axis=1) < 50).sum()


def test_nuscenes_info_resize(nusc_demo):
    d, info = nusc_demo
    f = NuScenesInfoReader(d, image_size=(800, 450)).read(info["token"]).frames[0]
    k = np.asarray(info["images"]["CAM_FRONT"]["cam2img"])
    assert f.image.shape == (450, 800, 3)
    np.testing.assert_allclose(f.intrinsics[0, 0], k[0, 0] / 2)


def _synthetic_lidarseg(pts):
    """Made-up but deterministic lidarseg indices: height and distance bands."""
    r = np.linalg.norm(pts[:, :2], axis=1)
    lab = np.where(pts[:, 2] < -1.5, 24, np.where(r < 10, 17, 28)).astype(np.uint8)  # road/car/manmade
    lab[::97] = 0    # noise -> ignore
    lab[::89] = 30   # vegetation
    return lab


@pytest.fixture(scope="module")
def nusc_raw(nusc_demo, tmp_path_factory):
    d, info = nusc_demo
    from PIL import Image

    root = tmp_path_factory.mktemp("nusc_raw")
    pts = np.fromfile(d / info["lidar_points"]["lidar_path"], np.float32).reshape(-1, 5)
    lab = _synthetic_lidarseg(pts)
    ego = np.asarray(info["ego2global"])
    cams = {}
    for ch in NUSCENES_CAMERAS:
        c = info["images"][ch]
        cams[ch] = {"name": c["img_path"], "image": np.asarray(Image.open(d / c["img_path"]).convert("RGB")),
                    "intrinsics": np.asarray(c["cam2img"]), "cam2ego": np.asarray(c["cam2ego"]),
                    "ego2global": ego}
    sample = {"token": info["token"], "scene": "scene-0553", "timestamp": 1532402927647951,
              "lidar_name": info["lidar_points"]["lidar_path"], "points": pts, "lidarseg": lab,
              "lidar2ego": np.asarray(info["lidar_points"]["lidar2ego"]), "ego2global": ego,
              "cams": cams}
    write_nuscenes_raw(root, "v1.0-mini", [sample])
    return root, info, pts, lab


def test_nuscenes_raw_roundtrip(nusc_raw):
    root, info, pts, lab = nusc_raw
    r = NuScenesReader(root)
    assert r.version == "v1.0-mini"
    assert r.scene_ids("mini_train") == [info["token"]] and r.scene_ids("mini_val") == []
    s = r.read(info["token"])
    np.testing.assert_array_equal(s.xyz, pts[:, :3])
    far = np.linalg.norm(pts[:, :3], axis=1) > 50
    expect = nuscenes_labels(lab)
    expect[far] = -1
    np.testing.assert_array_equal(s.labels, expect)
    names = {n: (s.labels == i).sum() for i, n in enumerate(NUSCENES_CLASSES)}
    assert names["driveable_surface"] > 0 and names["car"] > 0 and names["manmade"] > 0
    assert names["vegetation"] > 0 and names["bus"] == 0
    l2e = np.asarray(info["lidar_points"]["lidar2ego"])
    for f in s.frames:
        c2e = np.asarray(info["images"][f.name]["cam2ego"])
        # Same ego pose for lidar and camera here, so cam->lidar = inv(lidar2ego) @ cam2ego.
        np.testing.assert_allclose(f.cam_to_world, np.linalg.inv(l2e) @ c2e, atol=1e-5)
        np.testing.assert_allclose(f.intrinsics, np.asarray(info["images"][f.name]["cam2img"]))
        # And close to the toolkit's lidar2cam, which used each camera's own ego pose.
        l2c = np.asarray(info["images"][f.name]["lidar2cam"])
        assert np.abs((f.cam_to_world @ l2c)[:3, 3]).max() < 0.5
        assert _points_in_view(s, f) > 1000


def test_nuscenes_raw_pickles_with_index(nusc_raw):
    root, info, _, _ = nusc_raw
    r = NuScenesReader(root)
    r2 = pickle.loads(pickle.dumps(r))
    assert r2._index is not None and r2.read(info["token"]).n_points == len(nusc_raw[2])


def test_nuscenes_general_map_is_the_official_one():
    assert len(NUSCENES_CATEGORIES) == 32
    assert sorted(set(NUSCENES_GENERAL_TO_16.values())) == sorted(NUSCENES_CLASSES)
    assert all(k in NUSCENES_CATEGORIES for k in NUSCENES_GENERAL_TO_16)
    lab = nuscenes_labels(np.arange(32))
    assert (lab >= 0).sum() == 20 and lab[31] == -1 and lab[2] == lab[3] == NUSCENES_CLASSES.index("pedestrian")


@pytest.fixture
def nusc_copy(nusc_raw, tmp_path):
    dst = tmp_path / "nusc"
    shutil.copytree(nusc_raw[0], dst)
    return dst, nusc_raw[1]["token"]


def test_nuscenes_lidarseg_wrong_length(nusc_copy):
    root, tok = nusc_copy
    p = next((root / "lidarseg/v1.0-mini").glob("*.bin"))
    p.write_bytes(p.read_bytes()[:-10])
    with pytest.raises(CorruptFileError, match=r"_lidarseg\.bin: .* rows, expected 34688"):
        NuScenesReader(root).read(tok)


def test_nuscenes_truncated_sweep(nusc_copy):
    root, tok = nusc_copy
    p = next((root / "samples/LIDAR_TOP").glob("*.bin"))
    p.write_bytes(p.read_bytes()[:-3])
    with pytest.raises(CorruptFileError, match=r"pcd\.bin: .*not a whole number of 5 x float32"):
        NuScenesReader(root).read(tok)


def test_nuscenes_label_outside_categories(nusc_copy):
    root, tok = nusc_copy
    p = next((root / "lidarseg/v1.0-mini").glob("*.bin"))
    raw = np.fromfile(p, np.uint8)
    raw[0] = 40
    raw.tofile(p)
    with pytest.raises(CorruptFileError, match=r"lidarseg indices \[40\]"):
        NuScenesReader(root).read(tok)


def test_nuscenes_missing_camera_image(nusc_copy):
    root, tok = nusc_copy
    next((root / "samples/CAM_BACK").glob("*.jpg")).unlink()
    with pytest.raises(InputError, match="CAM_BACK image of sample"):
        NuScenesReader(root).read(tok)


def test_nuscenes_missing_table_and_split(nusc_copy):
    root, tok = nusc_copy
    # A v1.0-mini tree: train/val are the official mini_train/mini_val, no file needed.
    r = NuScenesReader(root)
    assert r.scene_ids("train") == [tok] and r.scene_ids("val") == []
    with pytest.raises(InputError, match="v1.0-mini has no test scenes"):
        r.scene_ids("test")
    (root / "splits").mkdir()
    (root / "splits/val.txt").write_text("scene-0553\n")  # the user's own list wins
    assert NuScenesReader(root).scene_ids("val") == [tok]
    (root / "v1.0-mini/ego_pose.json").unlink()
    with pytest.raises(InputError, match=r"ego_pose\.json: missing nuScenes table"):
        NuScenesReader(root).scene_ids()


def test_nuscenes_official_split_lists():
    """The shipped lists are nuscenes-devkit's: 700 train, 150 val, 150 test scenes, unique,
    pairwise disjoint, and the mini splits are drawn from trainval."""
    train, val, test = (nuscenes_split_scenes(s) for s in ("train", "val", "test"))
    assert (len(train), len(val), len(test)) == (700, 150, 150)
    assert len(set(train)) == 700 and len(set(val)) == 150 and len(set(test)) == 150
    assert not set(train) & set(val) and not set(train) & set(test) and not set(val) & set(test)
    assert all(n.startswith("scene-") and len(n) == 10 for n in train + val + test)
    mini = set(nuscenes_split_scenes("mini_train")) | set(nuscenes_split_scenes("mini_val"))
    assert len(mini) == 10 and mini <= set(train) | set(val)
    # Spot checks against the devkit's file: first and last names of each list.
    assert (train[0], train[-1], val[0], val[-1]) == ("scene-0001", "scene-1110", "scene-0003",
                                                      "scene-1073")
    with pytest.raises(InputError, match="split"):
        nuscenes_split_scenes("bogus")


def test_nuscenes_trainval_uses_shipped_lists(nusc_copy):
    root, tok = nusc_copy
    (root / "v1.0-mini").rename(root / "v1.0-trainval")
    r = NuScenesReader(root)
    assert r.version == "v1.0-trainval"
    # scene-0553 is a val scene of the official trainval lists (a mini_train one in mini).
    assert r.scene_ids("val") == [tok] and r.scene_ids("train") == []
    shutil.copytree(root / "v1.0-trainval", root / "v1.0-mini")
    with pytest.raises(InputError, match=r"v1.0-mini', 'v1.0-trainval'.*--version"):
        NuScenesReader(root)
    assert NuScenesReader(root, version="v1.0-mini").scene_ids("train") == [tok]


def test_nuscenes_info_bad_lidar2cam(nusc_demo, tmp_path):
    d, info = nusc_demo
    for p in d.iterdir():
        shutil.copy(p, tmp_path / p.name)
    pkl = next(tmp_path.glob("*.pkl"))
    with open(pkl, "rb") as fh:
        obj = pickle.load(fh)
    obj["data_list"][0]["images"]["CAM_FRONT"]["lidar2cam"] = np.full((4, 4), np.inf).tolist()
    with open(pkl, "wb") as fh:
        pickle.dump(obj, fh)
    with pytest.raises(CorruptFileError, match=r"images\[CAM_FRONT\]\.lidar2cam"):
        NuScenesInfoReader(tmp_path).read(info["token"])


def test_nuscenes_tables_written_are_json(nusc_raw):
    root = nusc_raw[0]
    cats = json.loads((root / "v1.0-mini/category.json").read_text())
    assert [c["name"] for c in sorted(cats, key=lambda c: c["index"])] == list(NUSCENES_CATEGORIES)


# ----------------------------------------------------------- SemanticKITTI colour camera
def test_kitti_camera_frame_and_colours(shared_data, tmp_path):
    """image_2 + calib.txt: the scan gets the image as its frame, with the odometry
    convention (LiDAR -> camera 2 = [I | K^-1 P2[:, 3]] @ Tr); the points it sees take the
    colour of the pixel they project to, which in the made-up image is their class colour."""
    import _layouts as layouts

    from logosp.data.semantickitti import read_kitti_calib

    root = layouts.semantickitti(shared_data, tmp_path / "kitti")
    r = SemanticKITTIReader(root)
    assert r.has_frames(["00_000000"])
    s = r.read("00_000000")
    (frame,) = s.frames
    k, l2c = read_kitti_calib(root / "sequences/00/calib.txt")
    np.testing.assert_allclose(frame.intrinsics, k)
    np.testing.assert_allclose(frame.cam_to_world @ l2c, np.eye(4), atol=1e-9)
    # The camera looks along the LiDAR's +x: points ahead are in front of it.
    ahead = s.xyz[:, 0] > 5
    z = (s.xyz.astype(np.float64) @ l2c[:3, :3].T + l2c[:3, 3])[:, 2]
    assert (z[ahead] > 0).all() and (z[s.xyz[:, 0] < -5] < 0).all()
    coloured = (s.rgb != np.round(
        255 * np.clip(np.fromfile(root / "sequences/00/velodyne/000000.bin",
                                  np.float32).reshape(-1, 4)[:, 3], 0, 1))[:, None]).any(1)
    assert 0.05 < coloured.mean() < 0.6  # the front camera sees a part of the 360-degree scan
    assert not coloured[s.xyz[:, 0] < 0].any()
    # Resized images scale the intrinsics; no images: no frames, the remission grey stays.
    small = SemanticKITTIReader(root, image_size=(155, 47)).read("00_000000").frames[0]
    assert small.image.shape == (47, 155, 3)
    np.testing.assert_allclose(small.intrinsics[0, 0], k[0, 0] / 2)
    bare = SemanticKITTIReader(root, load_frames=False)
    assert not bare.has_frames(["00_000000"]) and bare.read("00_000000").frames == []


def test_kitti_bad_calibration(shared_data, tmp_path):
    import _layouts as layouts

    root = layouts.semantickitti(shared_data, tmp_path / "kitti")
    calib = root / "sequences/00/calib.txt"
    calib.write_text("\n".join(line for line in calib.read_text().splitlines()
                               if not line.startswith("Tr")))
    with pytest.raises(CorruptFileError, match=r"calib\.txt: needs a line 'Tr: '"):
        SemanticKITTIReader(root).read("00_000000")
    (root / "sequences/00/image_2/000001.png").unlink()
    with pytest.raises(InputError, match=r"000001\.png: missing colour image"):
        SemanticKITTIReader(root).read("00_000001")
