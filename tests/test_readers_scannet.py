"""ScanNet readers: the real toolkit-format sample, and the raw release layout written from it."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from logosp.data import Scene
from logosp.testing.layouts import scannet_sample_to_raw
from logosp.testing.layouts import write_ply
from logosp.data.classes import SCANNET_CLASSES, SCANNET_NYU40_IDS
from logosp.data.scannet import (
    ScanNetRawReader,
    ScanNetToolkitReader,
    nyu40_to_scannet20,
    read_scannet_label_map,
)
from logosp.exceptions import CorruptFileError, InputError

SCENE = "scene0000_00"


@pytest.fixture(scope="module")
def sample(shared_data):
    return shared_data / "scannet"


@pytest.fixture(scope="module")
def toolkit_scene(sample):
    return ScanNetToolkitReader(sample).read(SCENE)


@pytest.fixture(scope="module")
def raw_root(sample, tmp_path_factory):
    root = tmp_path_factory.mktemp("scannet_raw")
    scannet_sample_to_raw(sample / SCENE, sample / "scannetv2-labels.combined.tsv", root, [SCENE])
    return root


@pytest.fixture
def raw_copy(raw_root, tmp_path):
    """A private copy of the raw root that a test may damage."""
    dst = tmp_path / "scannet"
    shutil.copytree(raw_root, dst)
    return dst


def _projection_colour_error(scene, frame, border=10):
    wc = np.linalg.inv(frame.cam_to_world)
    p = scene.xyz.astype(np.float64) @ wc[:3, :3].T + wc[:3, 3]
    z = p[:, 2]
    uv = p[:, :2] / np.maximum(z, 1e-9)[:, None] @ frame.intrinsics[:2, :2].T + frame.intrinsics[:2, 2]
    inside = ((z > 0.1) & (uv[:, 0] >= border) & (uv[:, 0] < frame.width - border)
              & (uv[:, 1] >= border) & (uv[:, 1] < frame.height - border))
    if not inside.any():
        return 0, np.inf
    pix = frame.image[uv[inside, 1].astype(int), uv[inside, 0].astype(int)].astype(float)
    return inside.sum(), np.abs(pix - scene.rgb[inside]).mean()


# ----------------------------------------------------------------------- toolkit (real)
def test_toolkit_sample_labels_and_classes(sample, toolkit_scene):
    s = toolkit_scene
    assert isinstance(s, Scene) and s.class_names == SCANNET_CLASSES and s.num_classes == 20
    vert = np.load(sample / SCENE / "vert.npy")
    nyu = np.load(sample / SCENE / "sem_label_nyu40.npy").astype(np.int64)
    assert s.n_points == 81369
    np.testing.assert_array_equal(s.xyz, vert[:, :3])
    np.testing.assert_array_equal(s.rgb, vert[:, 3:6].astype(np.uint8))
    # Per class: the points of each evaluated NYU40 id, everything else ignored.
    for c, nyu_id in enumerate(SCANNET_NYU40_IDS):
        assert (s.labels == c).sum() == (nyu == nyu_id).sum()
    assert (s.labels == -1).sum() == (~np.isin(nyu, SCANNET_NYU40_IDS)).sum()
    # Names: the sample's largest classes are wall and floor; NYU40 22 (ceiling) is ignored.
    assert SCANNET_CLASSES[s.labels[nyu == 1][0]] == "wall"
    assert SCANNET_CLASSES[s.labels[nyu == 2][0]] == "floor"
    assert (s.labels[nyu == 22] == -1).all()


def test_toolkit_sample_frames_are_in_the_vertex_frame(toolkit_scene):
    """Poses are raw in the infos; the reader puts them into the aligned vertex frame. The
    data README measured 33-39 mean |RGB| error when done right, 65-77 for random pixels."""
    s = toolkit_scene
    assert [f.name for f in s.frames] == ["00000", "00011", "00102"]
    for f in s.frames:
        assert f.image.shape == (968, 1296, 3) and f.depth is None
        n, err = _projection_colour_error(s, f)
        assert n > 1000 and err < 45, (f.name, n, err)


def test_toolkit_unaligned_poses_do_not_match(sample, toolkit_scene):
    s = ScanNetToolkitReader(sample, aligned=False).read(SCENE)
    errs = [_projection_colour_error(s, f) for f in s.frames]
    right = [_projection_colour_error(toolkit_scene, f)[0] for f in toolkit_scene.frames]
    # Measured: frames 00000 and 00011 see 27k and 17k points with colour errors of 80-82
    # (33-39 aligned); 00102 sees none (18k aligned). Each frame must show the mismatch one
    # way or the other, and the colour comparison must be made on at least two frames: a
    # reader that ignored aligned=False gives the aligned counts and errors and fails both.
    compared = [(n, e) for n, e in errs if n >= 1000]
    assert len(compared) >= 2 and all(e > 50 for _, e in compared), errs
    for (n, e), n_right in zip(errs, right):
        assert (n >= 1000 and e > 50) or n < n_right / 10, (errs, right)


def test_toolkit_split_listing_and_stride(sample):
    r = ScanNetToolkitReader(sample, frame_stride=2)
    assert r.scene_ids("all") == [SCENE]
    assert [f.name for f in r.read(SCENE).frames] == ["00000", "00102"]
    with pytest.raises(InputError, match="no split list"):
        r.scene_ids("train")
    with pytest.raises(InputError, match="split"):
        r.scene_ids("bogus")


def test_toolkit_label_outside_nyu40(sample, tmp_path):
    d = tmp_path / SCENE
    shutil.copytree(sample / SCENE, d)
    sem = np.load(d / "sem_label_nyu40.npy")
    sem[5] = 41
    np.save(d / "sem_label_nyu40.npy", sem)
    with pytest.raises(CorruptFileError, match=r"sem_label_nyu40\.npy.*0\.\.40"):
        ScanNetToolkitReader(tmp_path).read(SCENE)


def test_nyu40_map():
    assert nyu40_to_scannet20([0, 1, 39, 40, 22]).tolist() == [-1, 0, 19, -1, -1]
    with pytest.raises(InputError, match="0..40"):
        nyu40_to_scannet20([41])


# ----------------------------------------------------------------------- raw layout
def test_raw_roundtrip_matches_toolkit(raw_root, toolkit_scene):
    r = ScanNetRawReader(raw_root, frame_stride=1, align_axes=True)
    assert r.scene_ids() == [SCENE]
    s = r.read(SCENE)
    t = toolkit_scene
    np.testing.assert_allclose(s.xyz, t.xyz, atol=1e-5)
    np.testing.assert_array_equal(s.rgb, t.rgb)
    np.testing.assert_array_equal(np.bincount(s.labels + 1, minlength=21),
                                  np.bincount(t.labels + 1, minlength=21))
    np.testing.assert_array_equal(s.labels, t.labels)
    assert [f.name for f in s.frames] == ["0", "11", "102"]
    for f, g in zip(s.frames, t.frames):
        np.testing.assert_allclose(f.cam_to_world, g.cam_to_world, atol=1e-6)
        # Depth camera: colour resized to 640x480 with the depth intrinsics.
        assert f.image.shape == (480, 640, 3) and f.depth.shape == (480, 640)
        np.testing.assert_allclose(f.intrinsics[0, 0], g.intrinsics[0, 0] * 640 / 1296, rtol=1e-6)
        _n, err = _projection_colour_error(s, f, border=5)
        assert err < 45


def test_raw_depth_is_metres_and_consistent(raw_root):
    s = ScanNetRawReader(raw_root, frame_stride=1).read(SCENE)  # raw mesh frame
    for f in s.frames:
        wc = np.linalg.inv(f.cam_to_world)
        p = s.xyz.astype(np.float64) @ wc[:3, :3].T + wc[:3, 3]
        z = p[:, 2]
        front = z > 0.1
        u = np.floor(f.intrinsics[0, 0] * p[front, 0] / z[front] + f.intrinsics[0, 2]).astype(int)
        v = np.floor(f.intrinsics[1, 1] * p[front, 1] / z[front] + f.intrinsics[1, 2]).astype(int)
        ok = (u >= 0) & (u < 640) & (v >= 0) & (v < 480)
        d = f.depth[v[ok], u[ok]]
        # The authors' depth test |d - z| <= 0.25 d: the visible points pass it.
        passed = (d > 0) & (np.abs(d - z[front][ok]) <= 0.25 * d)
        assert passed.mean() > 0.5 and 0.2 < np.median(d[d > 0]) < 10.0


def test_raw_unaligned_by_default_keeps_mesh_frame(raw_root, toolkit_scene):
    s = ScanNetRawReader(raw_root, load_frames=False).read(SCENE)
    assert s.frames == []
    assert np.abs(s.xyz - toolkit_scene.xyz).max() > 0.5  # raw vs axis-aligned coordinates


def test_raw_frame_stride_and_options(raw_root):
    ids = lambda **kw: [f.name for f in ScanNetRawReader(raw_root, **kw).read(SCENE).frames]
    assert ids(frame_stride=20) == ["0"]
    assert ids(frame_stride=11) == ["0", "11"]
    f = ScanNetRawReader(raw_root, frame_stride=1, camera="color", image_size=(320, 240)).read(SCENE).frames[0]
    assert f.image.shape == (240, 320, 3)
    with pytest.raises(InputError, match="frame_stride"):
        ScanNetRawReader(raw_root, frame_stride=0)
    with pytest.raises(InputError, match="camera"):
        ScanNetRawReader(raw_root, camera="ir")


def test_raw_split_lists(raw_copy):
    (raw_copy / "scannetv2_val.txt").write_text(f"{SCENE}\nscene0999_00\n")
    r = ScanNetRawReader(raw_copy)
    assert r.scene_ids("val") == [SCENE]
    with pytest.raises(InputError, match="scannetv2_train.txt"):
        r.scene_ids("train")


def test_raw_inf_pose_is_skipped(raw_copy):
    pose = raw_copy / "scans" / SCENE / "pose" / "11.txt"
    pose.write_text("\n".join(["-inf -inf -inf -inf"] * 4))
    s = ScanNetRawReader(raw_copy, frame_stride=1).read(SCENE)
    assert [f.name for f in s.frames] == ["0", "102"]


def test_raw_missing_pose_names_file(raw_copy):
    (raw_copy / "scans" / SCENE / "pose" / "11.txt").unlink()
    with pytest.raises(InputError, match=r"pose/11\.txt: missing pose"):
        ScanNetRawReader(raw_copy, frame_stride=1).read(SCENE)


def test_raw_ply_without_colours(raw_copy):
    d = raw_copy / "scans" / SCENE
    write_ply(d / f"{SCENE}_vh_clean_2.ply", np.zeros((81369, 3), np.float32))
    with pytest.raises(CorruptFileError, match=r"_vh_clean_2\.ply: PLY vertices have no colours"):
        ScanNetRawReader(raw_copy).read(SCENE)


def test_raw_truncated_ply(raw_copy):
    p = raw_copy / "scans" / SCENE / f"{SCENE}_vh_clean_2.ply"
    p.write_bytes(p.read_bytes()[:5000])
    with pytest.raises(CorruptFileError, match=r"_vh_clean_2\.ply: cannot read PLY"):
        ScanNetRawReader(raw_copy).read(SCENE)


def test_raw_category_outside_label_map(raw_copy):
    agg = raw_copy / "scans" / SCENE / f"{SCENE}.aggregation.json"
    data = json.loads(agg.read_text())
    data["segGroups"][0]["label"] = "flux capacitor"
    agg.write_text(json.dumps(data))
    with pytest.raises(CorruptFileError, match=r"aggregation\.json: raw category 'flux capacitor'"):
        ScanNetRawReader(raw_copy).read(SCENE)


def test_raw_segments_wrong_length(raw_copy):
    segs = raw_copy / "scans" / SCENE / f"{SCENE}_vh_clean_2.0.010000.segs.json"
    data = json.loads(segs.read_text())
    data["segIndices"] = data["segIndices"][:-3]
    segs.write_text(json.dumps(data))
    with pytest.raises(CorruptFileError, match=r"segs\.json: 81366 segment indices for 81369"):
        ScanNetRawReader(raw_copy).read(SCENE)


def test_raw_empty_scene(raw_copy):
    d = raw_copy / "scans" / SCENE
    write_ply(d / f"{SCENE}_vh_clean_2.ply", np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    with pytest.raises(CorruptFileError, match="empty scene"):
        ScanNetRawReader(raw_copy).read(SCENE)


def test_raw_test_scene_has_no_labels(raw_copy):
    d = raw_copy / "scans" / SCENE
    for p in d.glob("*.json"):
        p.unlink()
    assert ScanNetRawReader(raw_copy, load_frames=False).read(SCENE).labels is None


def test_label_map_reads_real_tsv(sample):
    m = read_scannet_label_map(sample / "scannetv2-labels.combined.tsv")
    assert m["wall"] == 1 and m["chair"] == 5 and len(m) > 500


def test_toolkit_mmdet3d_layout_with_split_pickle(sample, toolkit_scene, tmp_path):
    """``scannet_instance_data/<scene>_*.npy`` + ``scannet_infos_val.pkl`` + ``posed_images/``,
    with one pose marked invalid (skipped)."""
    import pickle

    src = sample / SCENE
    inst = tmp_path / "scannet_instance_data"
    inst.mkdir()
    shutil.copy(src / "vert.npy", inst / f"{SCENE}_vert.npy")
    shutil.copy(src / "sem_label_nyu40.npy", inst / f"{SCENE}_sem_label.npy")
    shutil.copytree(src / "color", tmp_path / "posed_images" / SCENE)
    with open(src / "scannet_infos.pkl", "rb") as fh:
        infos = pickle.load(fh)
    infos[0]["extrinsics"][1] = np.full((4, 4), -np.inf)
    with open(tmp_path / "scannet_infos_val.pkl", "wb") as fh:
        pickle.dump(infos, fh)
    r = ScanNetToolkitReader(tmp_path)
    assert r.scene_ids("val") == [SCENE] and r.scene_ids("all") == [SCENE]
    s = r.read(SCENE)
    np.testing.assert_array_equal(s.labels, toolkit_scene.labels)
    assert [f.name for f in s.frames] == ["00000", "00102"]
    np.testing.assert_allclose(s.frames[1].cam_to_world, toolkit_scene.frames[2].cam_to_world)
