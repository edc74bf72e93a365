import numpy as np
import pytest

from logosp.data import Frame, Scene, class_names
from logosp.exceptions import ConfigError, InputError


def _scene(**kw):
    n = kw.pop("n", 6)
    base = dict(name="s", xyz=np.arange(n * 3, dtype=np.float64).reshape(n, 3),
                rgb=np.full((n, 3), 7, np.uint8))
    base.update(kw)
    return Scene(**base)


def test_scene_casts_and_reports():
    s = _scene(labels=[0, 1, -1, 2, 0, 1], num_classes=3)
    assert s.xyz.dtype == np.float32 and s.labels.dtype == np.int64
    assert s.n_points == 6
    assert "labels" in repr(s)


@pytest.mark.parametrize("kw, match", [
    (dict(xyz=np.zeros((6, 2))), r"xyz: expected an array of shape \(N, 3\)"),
    (dict(n=0), "empty"),
    (dict(rgb=np.zeros((5, 3), np.uint8)), "5 colours for 6 points"),
    (dict(rgb=np.full((6, 3), 0.5)), "floats in \\[0, 1\\]"),
    (dict(rgb=np.full((6, 3), 300)), "must lie in \\[0, 255\\]"),
    (dict(labels=[0, 1, 2]), "3 labels for 6 points"),
    (dict(labels=[0, 1, 5, 0, 0, 0], num_classes=3), "id 5 out of range for 3 classes"),
    (dict(labels=[0, -2, 0, 0, 0, 0]), "below -1"),
    (dict(labels=[0.5] * 6), "non-integral"),
    (dict(normals=np.zeros((4, 3))), "4 normals for 6 points"),
    (dict(name=""), "non-empty string"),
    (dict(name="a/b"), "must not contain"),
    (dict(frames=["not a frame"]), "expected a Frame"),
    (dict(class_names=("a", "b"), num_classes=3), "2 class names"),
])
def test_scene_rejects_bad_input(kw, match):
    with pytest.raises(InputError, match=match):
        _scene(**kw)


def test_scene_rejects_nan_coordinates():
    xyz = np.zeros((6, 3))
    xyz[2, 1] = np.nan
    xyz[4, 0] = np.inf
    with pytest.raises(InputError, match="2 of 6 points have NaN/inf"):
        _scene(xyz=xyz)


def _rot(theta):
    c, s = np.cos(theta), np.sin(theta)
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    pose[:3, 3] = [1, 2, 3]
    return pose


def test_frame_valid_and_intrinsics_4x4():
    k4 = np.eye(4)
    k4[0, 0] = k4[1, 1] = 500
    f = Frame(np.zeros((4, 5, 3), np.uint8), k4, _rot(0.3), depth=np.ones((2, 3)), name="f0")
    assert f.intrinsics.shape == (3, 3) and f.height == 4 and f.width == 5
    assert f.depth.dtype == np.float32


@pytest.mark.parametrize("pose, match", [
    (np.eye(3), r"expected a \(4, 4\) pose"),
    (np.full((4, 4), -np.inf), "NaN/inf"),
    (np.diag([2.0, 1, 1, 1]), "not rigid"),
    (np.diag([-1.0, 1, 1, 1]), "not rigid"),
])
def test_frame_rejects_impossible_pose(pose, match):
    with pytest.raises(InputError, match=match):
        Frame(np.zeros((4, 4, 3), np.uint8), np.eye(3), pose)


def test_frame_rejects_bad_image_and_intrinsics():
    with pytest.raises(InputError, match="image"):
        Frame(np.zeros((4, 4), np.uint8), np.eye(3), np.eye(4))
    with pytest.raises(InputError, match="positive focal"):
        Frame(np.zeros((4, 4, 3), np.uint8), np.zeros((3, 3)), np.eye(4))
    with pytest.raises(InputError, match="depth"):
        Frame(np.zeros((4, 4, 3), np.uint8), np.eye(3), np.eye(4), depth=np.ones(4))


def test_class_tables():
    assert len(class_names("scannet")) == 20
    assert len(class_names("s3dis")) == 12
    assert len(class_names("nuscenes")) == 16
    assert len(class_names("semantickitti")) == 19
    assert len(class_names("demo")) >= 11
    with pytest.raises(ConfigError, match="unknown dataset"):
        class_names("kitti360")
