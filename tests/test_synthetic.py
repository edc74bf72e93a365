"""Tests of the embedded demo dataset (logosp.data.synthetic)."""

from __future__ import annotations

import numpy as np
import pytest

from logosp.data import Frame, Scene
from logosp.data.classes import DEMO_CLASSES
from logosp.data.synthetic import SCANNET_DEPTH_FOCAL, make_dataset, make_room
from logosp.exceptions import InputError
from logosp.utils.random import derive_seed

N_CLASSES = len(DEMO_CLASSES)


@pytest.fixture(scope="module")
def rooms():
    """Four rooms at the default settings (30k points, 8 frames of 180x240)."""
    return make_dataset(4, seed=0, show_progress=False)


def _project(scene: Scene, frame: Frame):
    """Pixel (u, v), camera depth z and an in-image mask of every point in ``frame``."""
    world_to_cam = np.linalg.inv(frame.cam_to_world)
    p = scene.xyz.astype(np.float64) @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    z = p[:, 2]
    k = frame.intrinsics
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(k[0, 0] * p[:, 0] / z + k[0, 2]).astype(np.int64, copy=False)
        v = np.round(k[1, 1] * p[:, 1] / z + k[1, 2]).astype(np.int64, copy=False)
    inside = (z > 0.1) & (u >= 0) & (u < frame.width) & (v >= 0) & (v < frame.height)
    return u, v, z, inside


def _hungarian_miou(pred: np.ndarray, gt: np.ndarray, num_classes: int) -> float:
    """mIoU after one-to-one Hungarian matching of clusters to classes (ignore = -1)."""
    try:
        from logosp.evaluation import segmentation_metrics
    except ImportError:
        segmentation_metrics = None
    if segmentation_metrics is not None:
        return segmentation_metrics(pred, gt, num_classes, ignore_index=-1)["mIoU"]
    from scipy.optimize import linear_sum_assignment

    keep = gt >= 0
    pred, gt = pred[keep], gt[keep]
    n_pred = int(pred.max()) + 1
    cm = np.zeros((n_pred, num_classes))
    np.add.at(cm, (pred, gt), 1)
    rows, cols = linear_sum_assignment(-cm)
    mapped = np.full(n_pred, -1)
    mapped[rows] = cols
    p = mapped[pred]
    ious = [((p == c) & (gt == c)).sum() / ((p == c) | (gt == c)).sum()
            for c in range(num_classes) if (gt == c).any()]
    return float(np.mean(ious))


def test_room_arrays(rooms):
    for scene in rooms:
        assert isinstance(scene, Scene)
        assert scene.xyz.shape == (30000, 3) and scene.xyz.dtype == np.float32
        assert scene.rgb.shape == (30000, 3) and scene.rgb.dtype == np.uint8
        assert scene.labels.dtype == np.int64
        assert scene.labels.min() >= -1 and scene.labels.max() < N_CLASSES
        assert scene.class_names == DEMO_CLASSES and scene.num_classes == N_CLASSES
        np.testing.assert_allclose(np.linalg.norm(scene.normals, axis=1), 1.0, atol=1e-5)
        # The room spans [0, Lx] x [0, Ly] x [0, Lz]; 3 mm sensor noise may push points out.
        assert scene.xyz.min() > -0.03
        floor = scene.labels == DEMO_CLASSES.index("floor")
        ceiling = scene.labels == DEMO_CLASSES.index("ceiling")
        assert np.abs(scene.xyz[floor, 2]).max() < 0.03
        assert np.all(scene.normals[floor] == [0, 0, 1])
        assert np.ptp(scene.xyz[ceiling, 2]) < 0.05
        assert np.all(scene.normals[ceiling] == [0, 0, -1])
        # Colour is not a constant: each class spans a range of colours.
        assert scene.rgb.std(axis=0).min() > 10
    assert [s.name for s in rooms] == ["room_0000", "room_0001", "room_0002", "room_0003"]
    # Rooms differ in size.
    extents = np.array([s.xyz.max(axis=0) for s in rooms])
    assert np.ptp(extents[:, 0]) > 0.2 or np.ptp(extents[:, 1]) > 0.2


def test_all_classes_and_clutter_appear(rooms):
    labels = np.concatenate([s.labels for s in rooms])
    counts = np.bincount(labels + 1, minlength=N_CLASSES + 1)
    assert counts[0] > 0, "no clutter (-1) points"
    missing = [DEMO_CLASSES[c] for c in range(N_CLASSES) if counts[c + 1] == 0]
    assert not missing, f"classes never generated: {missing}"


def test_deterministic_from_seed():
    kw = dict(n_points=3000, n_frames=2, image_size=(48, 64))
    a, b, c = make_room(11, **kw), make_room(11, **kw), make_room(12, **kw)
    for key in ("xyz", "rgb", "labels", "normals"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    for fa, fb in zip(a.frames, b.frames):
        np.testing.assert_array_equal(fa.image, fb.image)
        np.testing.assert_array_equal(fa.depth, fb.depth)
        np.testing.assert_array_equal(fa.cam_to_world, fb.cam_to_world)
    assert a.xyz.shape == c.xyz.shape
    assert not np.array_equal(a.xyz, c.xyz)
    assert not np.array_equal(a.frames[0].image, c.frames[0].image)
    assert a.name == "synthetic_11"


def test_dataset_room_is_reproducible_alone():
    kw = dict(n_points=2000, n_frames=1, image_size=(30, 40))
    rooms = make_dataset(2, seed=5, show_progress=False, **kw)
    alone = make_room(derive_seed(5, 1), name="room_0001", **kw)
    assert rooms[1].name == alone.name == "room_0001"
    np.testing.assert_array_equal(rooms[1].xyz, alone.xyz)
    np.testing.assert_array_equal(rooms[1].frames[0].image, alone.frames[0].image)
    assert not np.array_equal(rooms[0].xyz, rooms[1].xyz)


def test_sizes_are_configurable():
    scene = make_room(3, n_points=1234, n_frames=3, image_size=(60, 80))
    assert scene.n_points == 1234 and len(scene.frames) == 3
    f = scene.frames[0]
    assert f.image.shape == (60, 80, 3) and f.depth.shape == (60, 80)
    np.testing.assert_allclose(f.intrinsics[0, 0], SCANNET_DEPTH_FOCAL * 80 / 640)
    np.testing.assert_allclose(f.intrinsics[:2, 2], [39.5, 29.5])
    assert make_room(3, n_points=500, n_frames=0).frames == []


def test_frames_valid(rooms):
    for scene in rooms:
        assert len(scene.frames) == 8
        lo, hi = scene.xyz.min(axis=0), scene.xyz.max(axis=0)
        diag = float(np.linalg.norm(hi - lo))
        for f in scene.frames:
            assert f.image.shape == (180, 240, 3) and f.image.dtype == np.uint8
            assert f.depth.shape == (180, 240) and f.depth.dtype == np.float32
            pose = f.cam_to_world
            np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-9)
            assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
            eye = pose[:3, 3]
            assert np.all(eye > lo + 0.2) and np.all(eye < hi - 0.2), "camera outside the room"
            assert 1.0 < eye[2] < 2.5, "camera not at eye height"
            # Upright (image y has a -z world component), never straight up or down; even
            # frames look down at the furniture, odd ones level or up at the ceiling.
            assert pose[2, 1] < -0.3 and abs(pose[2, 2]) < 0.9
            valid = f.depth > 0
            assert valid.mean() > 0.9
            assert np.all(np.isfinite(f.depth))
            assert f.depth[valid].min() > 0.05 and f.depth[valid].max() < diag + 0.5
            assert f.image.std() > 5
        pitch = np.array([f.cam_to_world[2, 2] for f in scene.frames])
        assert np.all(pitch[0::2] < 0.0) and np.any(pitch[1::2] > 0.0)


def test_depth_agrees_with_geometry_and_occludes(rooms):
    near, front, behind, total = 0, 0, 0, 0
    for scene in rooms:
        for f in scene.frames:
            u, v, z, inside = _project(scene, f)
            d = np.zeros_like(z)
            d[inside] = f.depth[v[inside], u[inside]]
            seen = inside & (d > 0)
            total += int(seen.sum())
            # Visible points lie on the rendered surface (depth noise ~ 2 mm + 0.15 % z^2).
            near += int((seen & (np.abs(d - z) < 0.02 + 0.01 * z)).sum())
            # No point may lie in front of the rendered surface, except within a pixel of a
            # silhouette, where the rounded pixel shows what lies behind the point.
            front += int((seen & (z < d - 0.05 - 0.05 * d)).sum())
            # Points behind an object fail the 0.25 * d depth test.
            behind += int((seen & (z - d > 0.25 * d)).sum())
    assert total > 100000
    assert near / total > 0.4, f"only {near / total:.2f} of projected points on the surface"
    assert front / total < 0.02, f"{front / total:.3f} of points in front of the depth map"
    assert behind / total > 0.05, f"occlusion too rare: {behind / total:.3f}"


def test_point_colours_match_images(rooms):
    diffs = []
    for scene in rooms[:2]:
        for f in scene.frames:
            u, v, z, inside = _project(scene, f)
            d = np.zeros_like(z)
            d[inside] = f.depth[v[inside], u[inside]]
            seen = inside & (d > 0) & (np.abs(d - z) < 0.01 + 0.005 * z)
            pix = f.image[v[seen], u[seen]].astype(np.float64)
            diffs.append(np.abs(pix - scene.rgb[seen]).mean(axis=1))
    diffs = np.concatenate(diffs)
    # Exposure (+-10 %), vignetting and noise differ; the texture and light are the same.
    assert np.median(diffs) < 20, np.median(diffs)


def test_occluder_is_seen_in_front():
    # In every room some points are hidden in at least one frame while the pixel they fall
    # in shows a nearer surface of another class.
    scene = make_room(21, n_points=8000, n_frames=4, image_size=(90, 120))
    hits = 0
    for f in scene.frames:
        u, v, z, inside = _project(scene, f)
        d = np.zeros_like(z)
        d[inside] = f.depth[v[inside], u[inside]]
        hidden = inside & (d > 0) & (z > 1.25 * d)
        hits += int(hidden.sum())
    assert hits > 50


def test_kmeans_on_xyz_rgb_is_weak(rooms):
    from sklearn.cluster import KMeans

    # The baseline of the paper's tables: K-means of standardised xyz+rgb over the dataset,
    # clusters matched to classes by the Hungarian method.
    x = np.concatenate([np.hstack([s.xyz, s.rgb.astype(np.float32)]) for s in rooms])
    gt = np.concatenate([s.labels for s in rooms])
    x = (x - x.mean(axis=0)) / x.std(axis=0)
    pred = KMeans(n_clusters=N_CLASSES, n_init=1, random_state=0).fit_predict(x)
    miou = _hungarian_miou(pred, gt, N_CLASSES)
    assert miou < 0.25, f"K-means on xyz+rgb reaches mIoU {miou:.3f}: the rooms are too easy"
    # The same matching on the true labels with 10 % of them scrambled scores high, so the
    # bound above is a property of the features, not of the metric.
    rng = np.random.default_rng(0)
    noisy = np.where(gt >= 0, gt, 0)
    flip = rng.random(gt.size) < 0.1
    noisy[flip] = rng.integers(0, N_CLASSES, flip.sum())
    assert _hungarian_miou(noisy, gt, N_CLASSES) > 0.6


@pytest.mark.parametrize("kwargs, match", [
    (dict(n_points=0), "n_points: must be >= 1"),
    (dict(n_points=2.5), "n_points: expected an int"),
    (dict(n_points=True), "n_points: expected an int"),
    (dict(n_frames=-1), "n_frames: must be >= 0"),
    (dict(image_size=(4, 64)), r"image_size\[0\] \(height\): must be >= 8"),
    (dict(image_size=120), r"image_size: expected a pair"),
    (dict(image_size=(120, 160, 3)), r"image_size: expected a pair"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(InputError, match=match):
        make_room(0, **kwargs)


def test_bad_seed_and_count():
    with pytest.raises(InputError, match="seed: must be >= 0"):
        make_room(-3)
    with pytest.raises(InputError, match="seed: expected an int"):
        make_room("7")
    with pytest.raises(InputError, match="n_scenes: must be >= 1"):
        make_dataset(0)
