"""Tests of logosp.features.projection: exact synthetic cases, the depth test on a rendered
occluder, multi-view averaging, and the real ScanNet colour check."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from conftest import require_shared
import torch
import torch.nn.functional as F

from logosp.data import Frame
from logosp.exceptions import InputError
from logosp.features import (
    ProjectionResult,
    project_colors,
    project_features,
    visibility,
)

W, H, FOCAL = 64, 48, 50.0
SCANNET = Path(__file__).resolve().parents[2] / "shared" / "data" / "scannet" / "scene0000_00"


def _intrinsics(w=W, h=H, f=FOCAL):
    return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])


def _frame(pose=None, depth=None, w=W, h=H, f=FOCAL, name=""):
    img = np.zeros((h, w, 3), np.uint8)
    return Frame(img, _intrinsics(w, h, f), np.eye(4) if pose is None else pose,
                 depth=depth, name=name)


def _translation(x=0.0, y=0.0, z=0.0):
    pose = np.eye(4)
    pose[:3, 3] = (x, y, z)
    return pose


def _point_at_pixel(u, v, z, w=W, h=H, f=FOCAL):
    """World point (identity pose) that projects exactly to pixel (u, v) at depth z."""
    return [(u - (w - 1) / 2.0) * z / f, (v - (h - 1) / 2.0) * z / f, z]


def _plane(z, n=400, seed=0, half_x=1.0, half_y=0.7):
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-half_x, half_x, n), rng.uniform(-half_y, half_y, n),
                 np.full(n, z)].astype(np.float32)


def _analytic_pixels(xyz, w=W, h=H, f=FOCAL):
    u = f * xyz[:, 0] / xyz[:, 2] + (w - 1) / 2.0
    v = f * xyz[:, 1] / xyz[:, 2] + (h - 1) / 2.0
    return np.round(u), np.round(v)


# --------------------------------------------------------------------------------------
# exact synthetic cases
# --------------------------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["bilinear", "nearest", "bicubic"])
def test_constant_feature_map_on_a_plane(mode):
    xyz = _plane(2.0)
    value = torch.tensor([1.0, -2.0, 0.5, 3.0, 7.0])
    fmap = value[:, None, None].expand(5, 6, 8).clone()
    res = project_features(xyz, [_frame()], fmap[None], mode=mode)
    ui, vi = _analytic_pixels(xyz)
    inside = (ui >= 10) & (ui <= W - 11) & (vi >= 10) & (vi <= H - 11)
    assert inside.sum() > 50 and (~inside).sum() > 50   # the plane overflows the view
    np.testing.assert_array_equal(res.mask.numpy(), inside)
    np.testing.assert_array_equal(res.n_views.numpy(), inside.astype(np.int32))
    np.testing.assert_allclose(res.features[res.mask].numpy(),
                               np.broadcast_to(value.numpy(), (inside.sum(), 5)), rtol=1e-5)
    assert torch.all(res.features[~res.mask] == 0)
    assert res.features.dtype == torch.float32 and res.n_views.dtype == torch.int32
    assert res.mask.dtype == torch.bool


def test_linear_feature_map_bilinear_is_exact():
    # A feature map holding, per cell, the pixel coordinates of the cell centre under
    # align_corners=False geometry: bilinear lookup must return the point's own pixel.
    h, w = 12, 16
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    fmap = np.stack([(jj + 0.5) * W / w - 0.5, (ii + 0.5) * H / h - 0.5]).astype(np.float32)
    xyz = _plane(2.5, n=600, seed=1)
    res = project_features(xyz, [_frame()], [fmap], mode="bilinear")
    ui, vi = _analytic_pixels(xyz)
    m = res.mask.numpy()
    assert m.sum() > 200
    np.testing.assert_allclose(res.features.numpy()[m], np.c_[ui, vi][m], atol=1e-4)


def test_nearest_lookup_picks_the_cell_holding_the_pixel_centre():
    h, w = 5, 7   # sizes that do not divide the image: cells of fractional width
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    fmap = np.stack([jj, ii]).astype(np.float32)
    xyz = _plane(2.0, n=600, seed=2)
    res = project_features(xyz, [_frame()], [fmap], mode="nearest")
    ui, vi = _analytic_pixels(xyz)
    m = res.mask.numpy()
    want = np.c_[np.floor((ui + 0.5) * w / W), np.floor((vi + 0.5) * h / H)]
    np.testing.assert_array_equal(res.features.numpy()[m], want[m])


@pytest.mark.parametrize("mode,interp", [("bilinear", "bilinear"), ("nearest", "nearest-exact"),
                                         ("bicubic", "bicubic")])
def test_lookup_equals_upsampling_then_reading_the_pixel(mode, interp):
    rng = np.random.default_rng(3)
    fmap = torch.from_numpy(rng.standard_normal((3, 7, 9)).astype(np.float32))
    xyz = _plane(2.0, n=800, seed=4)
    res = project_features(xyz, [_frame()], fmap[None], mode=mode, border=0)
    kw = {} if interp == "nearest-exact" else {"align_corners": False}
    up = F.interpolate(fmap[None], size=(H, W), mode=interp, **kw)[0].numpy()
    ui, vi = _analytic_pixels(xyz)
    m = res.mask.numpy()
    assert m.sum() > 300
    want = up[:, vi[m].astype(int), ui[m].astype(int)].T
    np.testing.assert_allclose(res.features.numpy()[m], want, atol=1e-5)


def test_bilinear_lookup_is_close_to_bicubic_upsampling_on_smooth_maps():
    h, w = 6, 8
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    fmap = np.stack([np.sin(jj / 3.0) + np.cos(ii / 2.5)]).astype(np.float32)
    xyz = _plane(2.0, n=500, seed=5)
    a = project_features(xyz, [_frame()], [fmap], mode="bilinear").features.numpy()
    b = project_features(xyz, [_frame()], [fmap], mode="bicubic").features.numpy()
    spread = fmap.max() - fmap.min()
    assert np.abs(a - b).max() < 0.05 * spread
    assert np.abs(a - b).max() > 0   # they are different interpolants


def test_border_rejects_exactly_the_outer_pixels():
    z = 3.0
    pts = [_point_at_pixel(u, 20, z) for u in (9, 10, W - 11, W - 10)]
    pts += [_point_at_pixel(30, v, z) for v in (9, 10, H - 11, H - 10)]
    xyz = np.array(pts, np.float32)
    _, valid = visibility(xyz, _frame(), border=10)
    assert valid.tolist() == [False, True, True, False] * 2
    _, valid5 = visibility(xyz, _frame(), border=5)
    assert valid5.all()
    _, valid0 = visibility(np.array([_point_at_pixel(0, 0, z), _point_at_pixel(W - 1, H - 1, z),
                                     _point_at_pixel(W, 0, z)], np.float32), _frame(), border=0)
    assert valid0.tolist() == [True, True, False]


def test_points_behind_the_camera_are_rejected():
    # (0, 0, -2) would land on the principal point if the sign of z were ignored.
    xyz = np.array([[0.0, 0.0, -2.0], [0.0, 0.0, 2.0], [0.1, 0.1, 0.0]], np.float32)
    uv, valid = visibility(xyz, _frame(), border=10)
    assert valid.tolist() == [False, True, False]
    assert torch.isnan(uv[0]).all() and torch.isfinite(uv[1]).all()
    np.testing.assert_allclose(uv[1].numpy(), [(W - 1) / 2.0, (H - 1) / 2.0])
    res = project_features(xyz, [_frame()], torch.ones(1, 2, 4, 4))
    assert res.n_views.tolist() == [0, 1, 0]


def test_pose_is_applied_as_camera_to_world():
    # Camera at x=1, turned so that its optical axis (camera +z) is world +x: a point at
    # (3, 0, 0) sits on its optical axis, one at (-3, 0, 0) behind it.
    pose = np.eye(4)
    pose[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]   # camera z -> world +x
    pose[:3, 3] = (1.0, 0.0, 0.0)
    uv, valid = visibility(np.array([[3.0, 0.0, 0.0], [-3.0, 0.0, 0.0]], np.float32),
                           _frame(pose))
    assert valid.tolist() == [True, False]
    np.testing.assert_allclose(uv[0].numpy(), [(W - 1) / 2.0, (H - 1) / 2.0], atol=1e-5)


# --------------------------------------------------------------------------------------
# depth test on a rendered occluder
# --------------------------------------------------------------------------------------

WALL_Z = 4.0
BOX_MIN = np.array([-0.4, -0.3, 1.8])
BOX_MAX = np.array([0.4, 0.3, 2.4])


def _render_depth(w, h, f):
    """z-buffer of a far wall (z = 4) and a near box, seen from the origin along +z."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([(u - (w - 1) / 2.0) / f, (v - (h - 1) / 2.0) / f, np.ones_like(u)], -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (BOX_MIN - 0.0) / rays, (BOX_MAX - 0.0) / rays
    t_near = np.minimum(t1, t2).max(-1)
    t_far = np.maximum(t1, t2).min(-1)
    hit = (t_near <= t_far) & (t_far > 0)
    # rays have unit z, so the ray parameter t is the depth along the optical axis
    return np.where(hit, t_near, WALL_Z).astype(np.float32)


def _occluder_points():
    gx, gy = np.meshgrid(np.linspace(-1.5, 1.5, 31), np.linspace(-1.0, 1.0, 21))
    wall = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, WALL_Z)]
    bx, by = np.meshgrid(np.linspace(-0.35, 0.35, 8), np.linspace(-0.25, 0.25, 6))
    box = np.c_[bx.ravel(), by.ravel(), np.full(bx.size, BOX_MIN[2])]
    xyz = np.r_[wall, box].astype(np.float32)
    is_wall = np.r_[np.ones(len(wall), bool), np.zeros(len(box), bool)]
    # The box's shadow on the wall, seen from the camera: |x| < 4*0.4/1.8, |y| < 4*0.3/1.8.
    sx, sy = WALL_Z * BOX_MAX[0] / BOX_MIN[2], WALL_Z * BOX_MAX[1] / BOX_MIN[2]
    ax, ay = np.abs(xyz[:, 0]), np.abs(xyz[:, 1])
    hidden = is_wall & (ax < sx - 0.1) & (ay < sy - 0.1)
    clear = ~is_wall | (ax > sx + 0.1) | (ay > sy + 0.1)
    return xyz, hidden, clear


def test_depth_test_rejects_points_hidden_behind_the_box():
    xyz, hidden, clear = _occluder_points()
    assert hidden.sum() >= 20 and clear.sum() >= 200
    depth = _render_depth(W, H, FOCAL)
    assert np.isclose(depth[H // 2, W // 2], BOX_MIN[2]) and np.isclose(depth[2, 2], WALL_Z)
    _, with_depth = visibility(xyz, _frame(depth=depth), border=2)
    _, no_depth = visibility(xyz, _frame(), border=2)
    _, test_off = visibility(xyz, _frame(depth=depth), border=2, depth_ratio=None)
    assert not with_depth[torch.from_numpy(hidden)].any()
    assert with_depth[torch.from_numpy(clear)].all()
    assert no_depth.all() and test_off.all()


@pytest.mark.parametrize("scale", [0.5, 2.0])
def test_depth_at_another_resolution_is_sampled_proportionally(scale):
    xyz, hidden, clear = _occluder_points()
    wd, hd = int(W * scale), int(H * scale)
    # A depth camera sharing the optical centre: pixel centres scale as (u + 0.5) * s - 0.5.
    depth = _render_depth(wd, hd, FOCAL * scale)
    _, valid = visibility(xyz, _frame(depth=depth), border=2)
    assert not valid[torch.from_numpy(hidden)].any()
    assert valid[torch.from_numpy(clear)].all()


def test_missing_depth_rejects_the_view():
    xyz, _, clear = _occluder_points()
    depth = _render_depth(W, H, FOCAL)
    depth[:, : W // 2] = 0.0           # no measurement on the left half
    depth[: H // 3, W // 2:] = np.nan  # nor at the top right
    uv, valid = visibility(xyz, _frame(depth=depth), border=2)
    u, v = np.round(uv[:, 0].numpy()), np.round(uv[:, 1].numpy())
    assert not valid[torch.from_numpy((u < W // 2) | (v < H // 3))].any()
    ok = clear & (u >= W // 2) & (v >= H // 3) & (v <= H - 3) & (u <= W - 3)
    assert ok.sum() > 20 and valid[torch.from_numpy(ok)].all()


def test_depth_ratio_tolerance():
    # A point 20 % in front of the measured surface passes at 0.25 and fails at 0.1.
    depth = np.full((H, W), 5.0, np.float32)
    xyz = np.array([[0.0, 0.0, 4.0], [0.0, 0.0, 6.5]], np.float32)
    assert visibility(xyz, _frame(depth=depth), depth_ratio=0.25)[1].tolist() == [True, False]
    assert visibility(xyz, _frame(depth=depth), depth_ratio=0.1)[1].tolist() == [False, False]


# --------------------------------------------------------------------------------------
# several views
# --------------------------------------------------------------------------------------

def test_features_are_averaged_over_the_views_that_see_a_point():
    xyz = _plane(3.0, n=1000, seed=6, half_x=3.0, half_y=0.5)
    frames = [_frame(_translation(x=-1.0)), _frame(_translation(x=1.0))]
    a, b = torch.tensor([2.0, 0.0]), torch.tensor([4.0, 10.0])
    maps = torch.stack([a[:, None, None].expand(2, 3, 4), b[:, None, None].expand(2, 3, 4)])
    res = project_features(xyz, frames, maps)
    in0 = visibility(xyz, frames[0])[1].numpy()
    in1 = visibility(xyz, frames[1])[1].numpy()
    assert (in0 & in1).sum() > 50 and (in0 & ~in1).sum() > 50 and (~in0 & in1).sum() > 50
    assert (~in0 & ~in1).sum() > 50
    f, n = res.features.numpy(), res.n_views.numpy()
    np.testing.assert_array_equal(n, in0.astype(int) + in1.astype(int))
    np.testing.assert_allclose(f[in0 & in1], np.broadcast_to([3.0, 5.0], ((in0 & in1).sum(), 2)))
    np.testing.assert_allclose(f[in0 & ~in1], np.broadcast_to(a, ((in0 & ~in1).sum(), 2)))
    np.testing.assert_allclose(f[~in0 & in1], np.broadcast_to(b, ((~in0 & in1).sum(), 2)))
    np.testing.assert_array_equal(res.mask.numpy(), in0 | in1)


def _reference_nearest(xyz, frames, maps, border, depth_ratio):
    """A plain per-frame numpy implementation to check the batched one against."""
    n, d = len(xyz), maps[0].shape[0]
    acc, cnt = np.zeros((n, d)), np.zeros(n, int)
    for f, m in zip(frames, maps):
        w2c = np.linalg.inv(f.cam_to_world)
        cam = xyz.astype(np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            p = cam @ f.intrinsics.T
            u, v = np.round(p[:, 0] / z), np.round(p[:, 1] / z)
        ok = (z > 1e-6) & (u >= border) & (u < f.width - border) & (v >= border) \
            & (v < f.height - border)
        if f.depth is not None and depth_ratio is not None:
            hd, wd = f.depth.shape
            du = np.clip(np.floor((np.where(ok, u, 0) + 0.5) * wd / f.width), 0, wd - 1).astype(int)
            dv = np.clip(np.floor((np.where(ok, v, 0) + 0.5) * hd / f.height), 0, hd - 1).astype(int)
            dd = f.depth[dv, du]
            ok &= (dd > 0) & (np.abs(dd - z) <= depth_ratio * dd)
        _, mh, mw = m.shape
        cu = np.minimum(np.floor((u[ok] + 0.5) * mw / f.width), mw - 1).astype(int)
        cv = np.minimum(np.floor((v[ok] + 0.5) * mh / f.height), mh - 1).astype(int)
        acc[ok] += m[:, cv, cu].T
        cnt[ok] += 1
    seen = cnt > 0
    acc[seen] /= cnt[seen, None]
    return acc, cnt


def test_batched_chunked_projection_matches_a_plain_reference():
    rng = np.random.default_rng(7)
    xyz = rng.uniform([-2, -1.5, 1], [2, 1.5, 5], (3000, 3)).astype(np.float32)
    frames, maps = [], []
    for i, (w, h) in enumerate([(64, 48), (80, 60), (64, 48), (50, 40), (96, 72)]):
        ang = rng.uniform(-0.3, 0.3)
        pose = np.eye(4)
        pose[:3, :3] = [[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]]
        pose[:3, 3] = rng.uniform(-0.3, 0.3, 3)
        depth = None
        if i % 2 == 0:   # depth on some frames, at its own resolution, with holes
            depth = rng.uniform(1.0, 6.0, (h // 2 + i, w // 2 + 1)).astype(np.float32)
            depth[rng.random(depth.shape) < 0.1] = 0
        frames.append(_frame(pose, depth=depth, w=w, h=h, f=0.8 * w))
        maps.append(rng.standard_normal((4, 3 + i, 5 + 2 * i)).astype(np.float32))
    want_f, want_n = _reference_nearest(xyz, frames, maps, border=3, depth_ratio=0.25)
    assert (want_n >= 2).sum() > 100 and (want_n == 0).sum() > 100
    for chunk, fb in [(65536, 8), (257, 2), (1000, 1)]:
        res = project_features(xyz, frames, maps, border=3, mode="nearest", chunk_size=chunk,
                               frame_batch=fb)
        np.testing.assert_array_equal(res.n_views.numpy(), want_n)
        np.testing.assert_allclose(res.features.numpy(), want_f, atol=1e-5)


def test_feature_maps_none_counts_views_only_and_numpy_result():
    xyz = _plane(2.0, n=200)
    res = project_features(xyz, [_frame(), _frame(_translation(x=0.2))], None)
    assert res.features.shape == (200, 0)
    out = res.numpy()
    assert isinstance(out, ProjectionResult) and isinstance(out.n_views, np.ndarray)
    assert out.n_views.dtype == np.int32 and out.mask.dtype == bool
    np.testing.assert_array_equal(out.mask, out.n_views > 0)


def test_float16_maps_and_tensor_inputs():
    xyz = torch.from_numpy(_plane(2.0, n=300))
    maps = torch.randn(2, 8, 6, 8, generator=torch.Generator().manual_seed(0))
    frames = [_frame(), _frame(_translation(y=0.1))]
    full = project_features(xyz, frames, maps)
    half = project_features(xyz, frames, maps.half())
    assert full.features.device.type == "cpu"
    np.testing.assert_allclose(half.features.numpy(), full.features.numpy(), atol=1e-2)


# --------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------

def test_clear_errors_on_bad_input():
    xyz = _plane(2.0, n=10)
    fr = [_frame(), _frame()]
    maps = torch.zeros(2, 3, 4, 4)
    with pytest.raises(InputError, match="3 feature maps for 2 frames"):
        project_features(xyz, fr, torch.zeros(3, 3, 4, 4))
    with pytest.raises(InputError, match=r"feature_maps: expected a \(n_frames, D, h, w\)"):
        project_features(xyz, fr, torch.zeros(2, 4, 4))
    with pytest.raises(InputError, match=r"feature_maps\[1\]: expected shape \(D, h, w\)"):
        project_features(xyz, fr, [torch.zeros(3, 4, 4), torch.zeros(3, 4)])
    with pytest.raises(InputError, match="differs from feature_maps\\[0\\]'s 3"):
        project_features(xyz, fr, [torch.zeros(3, 4, 4), torch.zeros(5, 4, 4)])
    bad = maps.clone()
    bad[1, 0, 0, 0] = float("nan")
    with pytest.raises(InputError, match=r"feature_maps\[1\]: contains NaN"):
        project_features(xyz, fr, bad)
    huge = torch.full((2, 3, 4, 4), 1e38)   # finite, though its sum overflows
    assert torch.isfinite(project_features(xyz, fr, huge).features).all()
    with pytest.raises(InputError, match=r"xyz: expected shape \(n_points, 3\)"):
        project_features(xyz[:, :2], fr, maps)
    nan_xyz = xyz.copy()
    nan_xyz[3, 1] = np.nan
    with pytest.raises(InputError, match="1 of 10 points have NaN"):
        project_features(nan_xyz, fr, maps)
    with pytest.raises(InputError, match="mode: expected one of"):
        project_features(xyz, fr, maps, mode="cubic")
    with pytest.raises(InputError, match="border"):
        project_features(xyz, fr, maps, border=-1)
    with pytest.raises(InputError, match="depth_ratio"):
        project_features(xyz, fr, maps, depth_ratio=0)
    with pytest.raises(InputError, match="chunk_size"):
        project_features(xyz, fr, maps, chunk_size=0)
    with pytest.raises(InputError, match="frames: empty"):
        project_features(xyz, [], None)
    with pytest.raises(InputError, match=r"frames\[1\]: expected a logosp.data.Frame"):
        project_features(xyz, [_frame(), "frame.jpg"], None)
    with pytest.raises(InputError, match="frame: expected a logosp.data.Frame"):
        visibility(xyz, None)


# --------------------------------------------------------------------------------------
# the real ScanNet sample
# --------------------------------------------------------------------------------------

def load_scannet_sample(folder: Path):
    """Frames and points of the ScanNet sample, both in raw mesh coordinates.

    ``vert.npy`` is axis-aligned while the poses in ``scannet_infos.pkl`` are raw, so the
    vertices are mapped back with ``inv(axis_align_matrix)``.

    Returns
    -------
    xyz_raw : ndarray (N, 3) float32, rgb : ndarray (N, 3) float32, frames : list of Frame,
    axis_align : ndarray (4, 4)
    """
    from PIL import Image

    with open(folder / "scannet_infos.pkl", "rb") as fh:
        info = pickle.load(fh)
    info = info[0] if isinstance(info, list) else info
    vert = np.load(folder / "vert.npy")
    align = np.asarray(info["annos"]["axis_align_matrix"], dtype=np.float64)
    homo = np.c_[vert[:, :3].astype(np.float64), np.ones(len(vert))]
    xyz_raw = (homo @ np.linalg.inv(align).T)[:, :3].astype(np.float32)
    frames = []
    for pose, rel in zip(info["extrinsics"], info["img_paths"]):
        path = folder / "color" / Path(rel).name
        img = np.asarray(Image.open(path).convert("RGB"))
        frames.append(Frame(img, np.asarray(info["intrinsics"])[:3, :3], pose, name=path.stem))
    return xyz_raw, vert[:, 3:6].astype(np.float32), frames, align


@pytest.fixture(scope="module")
def scannet_sample():
    if not SCANNET.is_dir():
        require_shared("scannet", "scene0000_00")
    return load_scannet_sample(SCANNET)


def test_scannet_projected_colours_match_vertex_colours(scannet_sample):
    xyz, rgb, frames, align = scannet_sample
    assert len(frames) == 3 and frames[0].image.shape == (968, 1296, 3)
    res = project_colors(xyz, frames, border=10).numpy()
    m = res.mask
    assert 0.2 < m.mean() < 0.6            # 3 frames see about a third of the room
    mae = np.abs(res.features[m] - rgb[m]).mean()
    rng = np.random.default_rng(0)
    for f in frames:
        one = project_colors(xyz, [f], border=10).numpy()
        k = one.mask
        frame_mae = np.abs(one.features[k] - rgb[k]).mean()
        rand = f.image[rng.integers(0, f.height, k.sum()), rng.integers(0, f.width, k.sum())]
        rand_mae = np.abs(rand.astype(np.float32) - rgb[k]).mean()
        assert 25 < frame_mae < 45, (f.name, frame_mae)
        assert rand_mae > 55 and rand_mae - frame_mae > 20, (f.name, frame_mae, rand_mae)
    assert 25 < mae < 45, mae
    # Equivalently, the poses composed with the alignment act on the aligned vertices.
    aligned = (np.c_[xyz.astype(np.float64), np.ones(len(xyz))] @ align.T)[:, :3]
    frames_al = [Frame(f.image, f.intrinsics, align @ f.cam_to_world) for f in frames]
    res_al = project_colors(aligned.astype(np.float32), frames_al).numpy()
    assert (res_al.mask != m).mean() < 1e-3
    both = res_al.mask & m
    assert np.abs(res_al.features[both] - res.features[both]).mean() < 0.5


def test_scannet_wrong_coordinates_break_the_colour_check(scannet_sample):
    # Without undoing the axis alignment the check must fail: it is a real calibration test.
    xyz, rgb, frames, align = scannet_sample
    aligned = (np.c_[xyz.astype(np.float64), np.ones(len(xyz))] @ align.T)[:, :3]
    res = project_colors(aligned.astype(np.float32), frames).numpy()
    m = res.mask
    # The wrong frame still puts many points in view (29k of 81k measured), so the colour
    # comparison below is made on real samples, not on an empty mask.
    assert m.sum() > 1000, m.sum()
    # 75 measured; right-frame errors are 25-45 and random pixels' above 55 (the test above).
    assert np.abs(res.features[m] - rgb[m]).mean() > 50
