"""S3DIS reader on rooms written in the Aligned_Version layout (from the real ScanNet sample,
classes renamed to S3DIS's), with 2D-3D-S frames."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from logosp.testing.layouts import render_depth, write_2d3ds_frame, write_s3dis_room
from logosp.data.classes import S3DIS_CLASSES
from logosp.data.s3dis import S3DISReader, s3dis_split_areas
from logosp.data.scannet import ScanNetToolkitReader
from logosp.exceptions import CorruptFileError, InputError

#: NYU40 id -> S3DIS annotation class, for turning the ScanNet sample into a room.
NYU_TO_S3DIS = {1: "wall", 2: "floor", 22: "ceiling", 5: "chair", 7: "table", 14: "table",
                6: "sofa", 8: "door", 9: "window", 10: "bookcase", 38: "beam", 40: "stairs"}


@pytest.fixture(scope="module")
def source(shared_data):
    d = shared_data / "scannet" / "scene0000_00"
    scene = ScanNetToolkitReader(shared_data / "scannet").read("scene0000_00")
    nyu = np.load(d / "sem_label_nyu40.npy").astype(np.int64)
    inst = np.load(d / "ins_label.npy").astype(np.int64)
    return scene, nyu, inst


def _objects(xyz, rgb, nyu, inst):
    objs = []
    for k in np.unique(inst):
        m = inst == k
        cls = NYU_TO_S3DIS.get(int(nyu[m][0]), "clutter")
        objs.append((cls, xyz[m], rgb[m]))
    return objs


def _rotation(angle, xyz):
    theta = (2.0 - angle / 180.0) * np.pi
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    centre = (xyz.max(0).astype(np.float64) + xyz.min(0)) / 2
    return rot, centre


@pytest.fixture(scope="module")
def s3dis_root(source, tmp_path_factory):
    scene, nyu, inst = source
    base = tmp_path_factory.mktemp("s3dis")
    root = base / "Stanford3dDataset_v1.2_Aligned_Version"
    frames = base / "Stanford2d3dDataset_noXYZ"
    xyz = np.round(scene.xyz.astype(np.float64), 3)
    # Area 1: angle 0 (frames as-is). Area 5: the room rotated by 90 degrees in the aligned
    # release, frames in the unrotated 2D-3D-S frame.
    write_s3dis_room(root, 1, "office_1", _objects(xyz, scene.rgb, nyu, inst), alignment_angle=0)
    rot, centre = _rotation(90, xyz)
    xyz5 = np.round((xyz - centre) @ rot.T + centre, 3)
    write_s3dis_room(root, 5, "office_1", _objects(xyz5, scene.rgb, nyu, inst), alignment_angle=90)
    write_s3dis_room(root, 5, "hallway_2", _objects(xyz[:2000], scene.rgb[:2000], nyu[:2000],
                                                    inst[:2000]), alignment_angle=180)
    for area in ("area_1", "area_5a"):
        for i, f in enumerate(scene.frames):
            k = f.intrinsics.copy()
            k[:2] *= 0.5
            small = f.image[::2, ::2]
            depth = render_depth(xyz, f.cam_to_world, k, small.shape[1], small.shape[0])
            write_2d3ds_frame(frames, area, "office_1", "abc123", i, image=small, intrinsics=k,
                              cam_to_world=f.cam_to_world, depth=depth)
    return root, frames, xyz, nyu, inst


def _expected(nyu, inst):
    lab = np.full(len(nyu), -1)
    for k in np.unique(inst):
        m = inst == k
        cls = NYU_TO_S3DIS.get(int(nyu[m][0]), "clutter")
        lab[m] = S3DIS_CLASSES.index(cls) if cls in S3DIS_CLASSES else -1
    return lab


def test_splits():
    assert s3dis_split_areas("train") == (1, 2, 3, 4, 6)
    assert s3dis_split_areas("val") == (5,)
    assert s3dis_split_areas("fold_3_train") == (1, 2, 4, 5, 6)
    assert s3dis_split_areas("area_2") == (2,) and s3dis_split_areas("Area_4") == (4,)
    with pytest.raises(InputError, match="fold_"):
        s3dis_split_areas("fold_7_val")


def test_room_labels_and_coordinates(s3dis_root):
    root, _, xyz, nyu, inst = s3dis_root
    r = S3DISReader(root, frames_root=None, load_frames=False)
    assert r.scene_ids("all") == ["Area_1_office_1", "Area_5_hallway_2", "Area_5_office_1"]
    assert r.scene_ids("fold_1_val") == ["Area_1_office_1"]
    assert r.scene_ids("val") == ["Area_5_hallway_2", "Area_5_office_1"]
    s = r.read("Area_1_office_1")
    assert s.class_names == S3DIS_CLASSES and s.n_points == len(xyz)
    expect = _expected(nyu, inst)
    np.testing.assert_array_equal(np.bincount(s.labels + 1, minlength=13),
                                  np.bincount(expect + 1, minlength=13))
    # Same points per class (order differs: files are concatenated in sorted order).
    for c in range(-1, 12):
        np.testing.assert_allclose(np.sort(s.xyz[s.labels == c], axis=0),
                                   np.sort(xyz[expect == c], axis=0), atol=1e-6)
    # stairs and clutter are ignored; ceiling, wall, floor are read by name.
    assert (root / "Area_1/office_1/Annotations/stairs_1.txt").is_file()
    assert (s.labels == -1).sum() == (expect == -1).sum() >= (nyu == 40).sum() > 0
    for name in ("ceiling", "floor", "wall", "sofa", "table", "door", "window"):
        assert (s.labels == S3DIS_CLASSES.index(name)).sum() > 0


def test_frames_unrotated_room(s3dis_root):
    root, frames, _xyz, _, _ = s3dis_root
    s = S3DISReader(root, frames_root=frames, frame_stride=1).read("Area_1_office_1")
    assert [f.name for f in s.frames] == ["abc123_0", "abc123_1", "abc123_2"]
    for f in s.frames:
        assert f.image.shape == (484, 648, 3) and f.depth.dtype == np.float32
        valid = f.depth > 0
        assert valid.mean() > 0.005 and 0.2 < np.median(f.depth[valid]) < 10
    # Stride counts frames per camera.
    assert len(S3DISReader(root, frames_root=frames, frame_stride=2).read("Area_1_office_1").frames) == 2


def _project(xyz, frame):
    wc = np.linalg.inv(frame.cam_to_world)
    p = xyz.astype(np.float64) @ wc[:3, :3].T + wc[:3, 3]
    return p[:, :2] / p[:, 2:3] @ frame.intrinsics[:2, :2].T + frame.intrinsics[:2, 2], p[:, 2]


def test_frames_follow_the_alignment_rotation(s3dis_root):
    root, frames, xyz, _, _ = s3dis_root
    a1 = S3DISReader(root, frames_root=frames, frame_stride=1).read("Area_1_office_1")
    a5 = S3DISReader(root, frames_root=frames, frame_stride=1).read("Area_5_office_1")
    assert len(a5.frames) == 3
    # The same physical points project to the same pixels in both rooms.
    o1 = np.lexsort(a1.xyz.T[::-1])
    rot, centre = _rotation(90, xyz)
    back = (a5.xyz.astype(np.float64) - centre) @ rot + centre  # undo the rotation
    o5 = np.lexsort(np.round(back, 3).T[::-1])
    for f1, f5 in zip(a1.frames, a5.frames):
        uv1, z1 = _project(a1.xyz[o1], f1)
        uv5, z5 = _project(a5.xyz[o5], f5)
        np.testing.assert_allclose(z5, z1, atol=2e-3)
        np.testing.assert_allclose(uv5[z1 > 0.5], uv1[z1 > 0.5], atol=2.0)
    # Unaligned reading of the rotated room does not line up.
    bad = S3DISReader(root, frames_root=frames, frame_stride=1, aligned=False).read("Area_5_office_1")
    uv1, z1 = _project(a1.xyz[o1], a1.frames[0])
    uvb, _ = _project(bad.xyz[o5], bad.frames[0])
    assert np.median(np.abs(uvb - uv1)[z1 > 0.5]) > 50


@pytest.fixture
def copy_root(s3dis_root, tmp_path):
    dst = tmp_path / "Stanford3dDataset_v1.2_Aligned_Version"
    shutil.copytree(s3dis_root[0], dst)
    return dst


def test_unknown_class_file(copy_root):
    (copy_root / "Area_5/hallway_2/Annotations/alien_1.txt").write_text("0 0 0 1 2 3\n")
    with pytest.raises(CorruptFileError, match=r"alien_1\.txt: unknown S3DIS class 'alien'"):
        S3DISReader(copy_root).read("Area_5_hallway_2")


def test_malformed_line_names_file_and_line(copy_root):
    p = copy_root / "Area_5/hallway_2/Annotations/wall_1.txt"
    lines = p.read_text().splitlines()
    lines[2] = "1.0 2.0 3.0 4 5"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(CorruptFileError, match=r"wall_1\.txt: expected 6 numbers .* line 3 has 5"):
        S3DISReader(copy_root).read("Area_5_hallway_2")


def test_stray_control_byte_is_removed(copy_root):
    p = copy_root / "Area_5/hallway_2/Annotations/wall_1.txt"
    good = S3DISReader(copy_root).read("Area_5_hallway_2")
    data = p.read_bytes()
    p.write_bytes(data[:20] + b"\x10" + data[20:])
    again = S3DISReader(copy_root).read("Area_5_hallway_2")
    np.testing.assert_array_equal(good.xyz, again.xyz)


def test_empty_room_and_missing_things(copy_root, s3dis_root):
    for p in (copy_root / "Area_5/hallway_2/Annotations").iterdir():
        p.unlink()
    with pytest.raises(CorruptFileError, match="empty room"):
        S3DISReader(copy_root).read("Area_5_hallway_2")
    with pytest.raises(InputError, match="Area_<N>_<room>"):
        S3DISReader(copy_root).read("office_1")
    with pytest.raises(InputError, match="missing S3DIS annotation folder"):
        S3DISReader(copy_root).read("Area_2_office_9")
    (copy_root / "Area_5/Area_5_alignmentAngle.txt").unlink()
    with pytest.raises(InputError, match="alignmentAngle.txt: missing alignment angles"):
        S3DISReader(copy_root, frames_root=s3dis_root[1]).read("Area_5_office_1")


def test_missing_depth_and_inf_pose(s3dis_root, tmp_path):
    root, frames, *_ = s3dis_root
    fr = tmp_path / "frames"
    shutil.copytree(frames, fr)
    pose = next((fr / "area_1/data/pose").glob("*frame_1_domain_pose.json"))
    pose.write_text('{"camera_k_matrix": [[1,0,0],[0,1,0],[0,0,1]], "camera_rt_matrix": '
                    '[[Infinity,0,0,0],[0,1,0,0],[0,0,1,0]]}')
    s = S3DISReader(root, frames_root=fr, frame_stride=1).read("Area_1_office_1")
    assert [f.name for f in s.frames] == ["abc123_0", "abc123_2"]
    next((fr / "area_1/data/depth").glob("*frame_2_domain_depth.png")).unlink()
    with pytest.raises(InputError, match=r"frame_2_domain_depth\.png: missing depth"):
        S3DISReader(root, frames_root=fr, frame_stride=1).read("Area_1_office_1")
