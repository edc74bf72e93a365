"""Per-scene extraction on the real ScanNet and nuScenes samples: a random-weight ViT's
features reach the points, and projecting the images themselves gives the right colours."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from conftest import missing_infra, require_shared
import torch
import torch.nn.functional as F

from logosp.data import Frame, Scene
from logosp.exceptions import InputError
from logosp.features.dinov2 import DINOv2Encoder, DINOv2ViT, ViTConfig
from logosp.features.encoders import PixelEncoder, to_image_tensor
from logosp.features.extract import (
    dataset_settings,
    extract_scene_features,
)
from logosp.features.projection import project_features

LUMA = np.array([0.299, 0.587, 0.114])


# ------------------------------------------------------------------------------ loaders
@pytest.fixture(scope="module")
def scannet_scene(shared_data):
    from logosp.data.scannet import ScanNetToolkitReader

    require_shared("scannet", "scene0000_00")
    return ScanNetToolkitReader(shared_data / "scannet").read("scene0000_00")


@pytest.fixture(scope="module")
def nuscenes_scene(shared_data):
    """The nuScenes keyframe in the LIDAR_TOP frame (6 cameras, no depth) and the lidar
    intensity of each point."""
    from logosp.data.nuscenes import NuScenesInfoReader

    folder = require_shared("nuscenes_demo")
    if not list(folder.glob("*.pkl")):
        missing_infra(f"no nuScenes info pickle in {folder}",
                      "restore the shared sample data (../shared/data/nuscenes_demo)")
    reader = NuScenesInfoReader(folder)
    scene = reader.read(reader.scene_ids()[0])
    info = pickle.loads(next(folder.glob("*.pkl")).read_bytes())["data_list"][0]
    raw = np.fromfile(folder / info["lidar_points"]["lidar_path"], np.float32).reshape(-1, 5)
    np.testing.assert_array_equal(scene.xyz, raw[:, :3])  # same points, same order
    return scene, raw[:, 3]


# ------------------------------------------------------------------------- encoders
class ImageEncoder(PixelEncoder):
    """The image itself as a 3-channel feature map (0-255): projects colours."""

    name, dim, stride = "image", 3, 1

    def encode(self, images, depths=None, intrinsics=None):
        return to_image_tensor(images) * 255.0


class PatchColourViT(DINOv2ViT):
    """A 'ViT' whose patch feature is the mean colour (0-255) of its 14x14 patch: checks that
    DINOv2Encoder's resize + patch grid line up with the projection's geometry."""

    def __init__(self, mean, std):
        super().__init__(ViTConfig(embed_dim=3, depth=1, num_heads=1, img_size=56))
        self._mean = torch.tensor(mean).view(1, 3, 1, 1)
        self._std = torch.tensor(std).view(1, 3, 1, 1)

    def forward(self, x):
        self._check_input(x)
        return F.avg_pool2d((x * self._std + self._mean) * 255.0, 14)


def _random_vit_encoder(input_size, seed=0):
    torch.manual_seed(seed)
    net = DINOv2ViT(ViTConfig(embed_dim=32, depth=2, num_heads=2, img_size=56, name="tiny"))
    return DINOv2Encoder(net, input_size=input_size)


def _colour_error(res_feats, mask, rgb, seed=0):
    """Mean |projected - point colour| and the same against shuffled points (baseline)."""
    got, ref = res_feats[mask], rgb[mask].astype(np.float32)
    perm = np.random.default_rng(seed).permutation(len(ref))
    return float(np.abs(got - ref).mean()), float(np.abs(got - ref[perm]).mean())


# ------------------------------------------------------------------------------ ScanNet
def test_scannet_random_vit_features(scannet_scene):
    s = dataset_settings("scannet")
    # A quarter of the authors' 952x1274 input keeps the random ViT fast on CPU.
    enc = _random_vit_encoder((238, 322))
    res = extract_scene_features(scannet_scene, enc, border=s["border"],
                                 depth_ratio=s["depth_ratio"], batch_size=2)
    n = scannet_scene.n_points
    assert res.features.shape == (n, 32) and res.features.dtype == np.float32
    assert res.n_frames == 3 and res.n_views.max() <= 3
    share = res.coverage
    print(f"ScanNet scene0000_00: {share:.1%} of {n} points have >= 1 view of 3 frames")
    assert 0.2 < share < 0.6  # 3 frames of a whole-room scan
    assert np.all(res.features[~res.mask] == 0)
    assert np.all(np.isfinite(res.features)) and np.abs(res.features[res.mask]).sum(1).min() > 0
    # Same as projecting the encoder's maps in one call (batching only sums differently).
    maps = enc.encode(np.stack([f.image for f in scannet_scene.frames]))
    ref = project_features(scannet_scene.xyz, scannet_scene.frames, maps, border=10).numpy()
    np.testing.assert_array_equal(res.n_views, ref.n_views)
    np.testing.assert_allclose(res.features, ref.features, atol=1e-5)


def test_scannet_colour_check(scannet_scene):
    res = extract_scene_features(scannet_scene, ImageEncoder(), border=10, depth_ratio=0.25,
                                 mode="nearest")
    err, base = _colour_error(res.features, res.mask, scannet_scene.rgb)
    print(f"ScanNet colour check: {err:.1f} vs {base:.1f} for shuffled points")
    assert err < 45 and err < 0.7 * base


def test_scannet_patch_grid_geometry(scannet_scene):
    # Patch-mean colours at the authors' input size: coarser than pixels, still matching.
    from logosp.features.dinov2 import IMAGENET_MEAN, IMAGENET_STD

    enc = DINOv2Encoder(PatchColourViT(IMAGENET_MEAN, IMAGENET_STD),
                        input_size=dataset_settings("scannet")["input_size"])
    assert enc.output_size(968, 1296) == (68, 91)
    res = extract_scene_features(scannet_scene, enc, border=10, depth_ratio=0.25)
    err, base = _colour_error(res.features, res.mask, scannet_scene.rgb)
    print(f"ScanNet patch-colour check: {err:.1f} vs {base:.1f} shuffled")
    assert err < 0.8 * base
    # A grid shifted by a single patch (what an off-by-one layout would give) is worse.
    shifted = torch.roll(enc.encode(np.stack([f.image for f in scannet_scene.frames])), 1, -1)
    bad = project_features(scannet_scene.xyz, scannet_scene.frames, shifted).numpy()
    err_bad, _ = _colour_error(bad.features, bad.mask, scannet_scene.rgb)
    assert err < err_bad


# ----------------------------------------------------------------------------- nuScenes
def _yaw(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    r = np.eye(4)
    r[0, 0], r[0, 2], r[2, 0], r[2, 2] = c, s, -s, c
    return r


def _lane_marking_contrast(scene, intensity, frames):
    """Luminance of the brightest-return ground points (paint) minus the median ground's."""
    res = extract_scene_features(Scene(scene.name, scene.xyz, scene.rgb, frames=frames),
                                 ImageEncoder(), border=5, depth_ratio=None, mode="nearest")
    ground = (scene.xyz[:, 2] < -1.4) & res.mask  # LIDAR_TOP sits 1.84 m above the road
    lum = res.features @ LUMA
    hi = ground & (intensity >= np.percentile(intensity[ground], 97))
    lo = ground & (intensity <= np.percentile(intensity[ground], 50))
    return float(lum[hi].mean() - lum[lo].mean())


def test_nuscenes_random_vit_features(nuscenes_scene):
    scene, _ = nuscenes_scene
    s = dataset_settings("nuscenes")
    assert s["border"] == 5 and s["depth_ratio"] is None
    enc = _random_vit_encoder((224, 392))
    res = extract_scene_features(scene, enc, border=s["border"], depth_ratio=s["depth_ratio"],
                                 batch_size=6)
    assert res.n_frames == 6 and res.features.shape == (scene.n_points, 32)
    share = res.coverage
    print(f"nuScenes keyframe: {share:.1%} of {scene.n_points} lidar points have >= 1 view")
    # Six cameras see all around but not the points above/below their field of view.
    assert 0.4 < share < 0.8
    # Every camera contributes: points in front of each camera get views from it.
    for f in scene.frames:
        alone = extract_scene_features(Scene("c", scene.xyz, scene.rgb, frames=[f]), enc,
                                       border=5, depth_ratio=None)
        assert alone.coverage > 0.05, f.name


def test_nuscenes_colour_checks(nuscenes_scene):
    scene, intensity = nuscenes_scene
    # 1. Lane paint returns strong lidar echoes and is bright in the images: only a correct
    # calibration puts high-intensity ground points on bright pixels (measured: ~14 grey
    # levels; a 2 degree yaw error halves it, 5 degrees reverses it).
    good = _lane_marking_contrast(scene, intensity, scene.frames)
    off = _lane_marking_contrast(scene, intensity,
                                 [Frame(f.image, f.intrinsics, f.cam_to_world @ _yaw(5))
                                  for f in scene.frames])
    print(f"nuScenes lane-marking contrast: {good:.1f} (5 deg yaw error: {off:.1f})")
    assert good > 8 and off < good - 5
    # 2. Where two cameras overlap, both see the same colour (relative to shuffled pairs);
    # images
    # given to the opposite cameras fail it.
    def pair_ratio(frames):
        cols, vis = [], []
        for f in frames:
            r = extract_scene_features(Scene("c", scene.xyz, scene.rgb, frames=[f]),
                                       ImageEncoder(), border=5, depth_ratio=None,
                                       mode="nearest")
            cols.append(r.features)
            vis.append(r.mask)
        cols, vis = np.stack(cols), np.stack(vis)
        both = np.nonzero(vis.sum(0) >= 2)[0]
        first = vis[:, both].argmax(0)
        second = len(frames) - 1 - vis[::-1, both].argmax(0)
        a, b = cols[first, both], cols[second, both]
        perm = np.random.default_rng(0).permutation(len(both))
        return np.abs(a - b).mean() / np.abs(a[perm] - b).mean(), len(both)
    ratio, n_pairs = pair_ratio(scene.frames)
    opposite = {"FRONT": "BACK", "BACK": "FRONT", "LEFT": "RIGHT", "RIGHT": "LEFT"}
    by_name = {f.name: f for f in scene.frames}
    swapped, _ = pair_ratio([
        Frame(by_name["_".join(opposite.get(w, w) for w in f.name.split("_"))].image,
              f.intrinsics, f.cam_to_world) for f in scene.frames])
    print(f"nuScenes overlap consistency: {ratio:.2f} over {n_pairs} points (swapped "
          f"images: {swapped:.2f})")
    # Measured: 0.68 vs 0.81 (street scenes share road-below, sky-above, so even swapped
    # images keep some agreement; the lane-marking check above is the sharper one).
    assert n_pairs > 500 and ratio < 0.75 and swapped - ratio > 0.08


# ------------------------------------------------------------------------ boundaries
def test_extract_validates_inputs(scannet_scene):
    enc = ImageEncoder()
    with pytest.raises(InputError, match="no frames"):
        extract_scene_features(Scene("e", np.zeros((2, 3)), np.zeros((2, 3), np.uint8)), enc)
    with pytest.raises(InputError, match="frame_stride"):
        extract_scene_features(scannet_scene, enc, frame_stride=0)
    with pytest.raises(InputError, match="expected a PixelEncoder"):
        extract_scene_features(scannet_scene, object())
    with pytest.raises(InputError, match="no feature settings for 'kitti'"):
        dataset_settings("kitti")

    class Broken(ImageEncoder):
        def encode(self, images, depths=None, intrinsics=None):
            return torch.zeros(len(images), 4, 2, 2)

    with pytest.raises(InputError, match=r"returned \(3, 4, 2, 2\), expected \(3, 3, h, w\)"):
        extract_scene_features(scannet_scene, Broken())


def test_frame_stride_and_batches_agree(scannet_scene):
    enc = _random_vit_encoder((112, 154), seed=3)
    one = extract_scene_features(scannet_scene, enc, batch_size=1)
    many = extract_scene_features(scannet_scene, enc, batch_size=3)
    np.testing.assert_array_equal(one.n_views, many.n_views)
    np.testing.assert_allclose(one.features, many.features, atol=1e-5)
    sub = extract_scene_features(scannet_scene, enc, frame_stride=2)
    assert sub.n_frames == 2 and sub.n_views.max() <= 2
