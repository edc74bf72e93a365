"""Tests of logosp.features.encoders: the protocol and the weight-free HandcraftedEncoder."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from logosp.exceptions import InputError
from logosp.features import HandcraftedEncoder, PixelEncoder, to_image_tensor
from logosp.features.encoders import _DEPTH_CHANNELS


def _images(b=2, h=48, w=64, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (b, h, w, 3), dtype=np.uint8)


def _cell_distance(a, b):
    return float(np.linalg.norm(a - b))


def test_output_shape_dtype_and_attributes():
    enc = HandcraftedEncoder()
    assert enc.dim == 384 and enc.stride == 4 and "handcrafted" in enc.name
    out = enc.encode(_images(3, 50, 70))
    assert out.shape == (3, 384, 12, 17) and out.dtype == torch.float32
    assert enc.output_size(50, 70) == (12, 17)
    assert torch.isfinite(out).all()
    enc8 = HandcraftedEncoder(dim=32, stride=8)
    assert enc8.encode(_images(1, 64, 96)).shape == (1, 32, 8, 12)
    # fewer output dims than descriptors: still a fixed orthonormal map
    small = HandcraftedEncoder(dim=8, stride=4)
    assert small.encode(_images(1)).shape == (1, 8, 12, 16)


def test_deterministic_and_seeded():
    imgs = _images()
    a = HandcraftedEncoder(dim=64, random_state=3).encode(imgs)
    b = HandcraftedEncoder(dim=64, random_state=3).encode(imgs)
    c = HandcraftedEncoder(dim=64, random_state=4).encode(imgs)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)
    # The seed only rotates the descriptor space: distances between cells are preserved.
    fa, fc = a[0].reshape(64, -1).T.double(), c[0].reshape(64, -1).T.double()
    dist = lambda f: (f[:, None, :] - f[None, :, :]).norm(dim=-1)
    torch.testing.assert_close(dist(fa), dist(fc), atol=1e-4, rtol=1e-4)


def test_a_frame_does_not_depend_on_the_rest_of_the_batch():
    enc = HandcraftedEncoder(dim=64)
    imgs = _images(3)
    rng = np.random.default_rng(1)
    depths = rng.uniform(1, 4, (3, 48, 64)).astype(np.float32)
    batch = enc.encode(imgs, depths)
    for i in range(3):
        one = enc.encode(imgs[i:i + 1], depths[i:i + 1])
        torch.testing.assert_close(one[0], batch[i], atol=1e-5, rtol=1e-5)


def test_uint8_and_float_inputs_agree_and_dtype_device_handling():
    enc = HandcraftedEncoder(dim=48)
    imgs = _images()
    ref = enc.encode(imgs)
    as_float = torch.from_numpy(imgs).permute(0, 3, 1, 2).double() / 255.0
    torch.testing.assert_close(enc.encode(as_float), ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(enc.encode(torch.from_numpy(imgs)), ref)
    cpu = HandcraftedEncoder(dim=48, device="cpu").encode(as_float.float())
    assert cpu.device.type == "cpu" and cpu.dtype == torch.float32
    torch.testing.assert_close(cpu, ref, atol=1e-5, rtol=1e-5)
    if torch.cuda.is_available():
        gpu = HandcraftedEncoder(dim=48).encode(as_float.cuda())
        assert gpu.device.type == "cuda"
        torch.testing.assert_close(gpu.cpu(), ref, atol=1e-3, rtol=1e-3)


def test_differently_textured_regions_get_different_descriptors():
    # Left half flat grey, right half a fine checkerboard of the same mean colour: only the
    # texture channels can tell them apart.
    h, w = 64, 96
    img = np.full((h, w, 3), 128, np.uint8)
    yy, xx = np.mgrid[:h, :w]
    check = ((yy // 2 + xx // 2) % 2).astype(bool)
    right = xx >= w // 2
    img[right & check] = 178
    img[right & ~check] = 78
    out = HandcraftedEncoder(dim=128, stride=4).encode(img[None])[0].numpy()
    left_cells = out[:, 4:12, 2:8].reshape(128, -1).T    # well inside each half
    right_cells = out[:, 4:12, 16:22].reshape(128, -1).T
    within = max(np.linalg.norm(left_cells - left_cells.mean(0), axis=1).max(),
                 np.linalg.norm(right_cells - right_cells.mean(0), axis=1).max())
    between = _cell_distance(left_cells.mean(0), right_cells.mean(0))
    assert between > 0.3 and between > 10 * within
    # and a different texture (coarser stripes) is different again
    img2 = np.full((h, w, 3), 128, np.uint8)
    img2[((xx // 6) % 2).astype(bool)] = 178
    img2[~((xx // 6) % 2).astype(bool)] = 78
    stripes = HandcraftedEncoder(dim=128).encode(img2[None])[0].numpy()
    s_cells = stripes[:, 4:12, 16:22].reshape(128, -1).T
    assert _cell_distance(s_cells.mean(0), right_cells.mean(0)) > 0.1


def test_different_colours_get_different_descriptors():
    img = np.zeros((1, 32, 64, 3), np.uint8)
    img[0, :, :32] = (200, 40, 40)
    img[0, :, 32:] = (40, 40, 200)
    out = HandcraftedEncoder(dim=64).encode(img)[0].numpy()
    assert _cell_distance(out[:, 4, 2], out[:, 4, 13]) > 0.5
    assert _cell_distance(out[:, 4, 2], out[:, 5, 3]) < 1e-4


def _plane_depth(h, w, k, tilt):
    """Depth of the plane z = 2 + tilt * y (camera frame) seen through intrinsics k."""
    v = np.arange(h, dtype=np.float64)[:, None].repeat(w, 1)
    ray_y = (v - k[1, 2]) / k[1, 1]
    return (2.0 / (1.0 - tilt * ray_y)).astype(np.float32)


def test_depth_geometry_normals_and_variation():
    h, w = 48, 64
    k = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    enc = HandcraftedEncoder(dim=64, scales=(1,))
    img = np.full((1, h, w, 3), 100, np.uint8)
    flat = _plane_depth(h, w, k, 0.0)
    tilted = _plane_depth(h, w, k, 1.0)   # z = 2 + y: normal ∝ (0, 1, -1) toward camera
    d_flat = enc._depth_descriptors(torch.from_numpy(flat)[None], torch.tensor(k).float()[None],
                                    (h, w), enc.output_size(h, w))
    d_tilt = enc._depth_descriptors(torch.from_numpy(tilted)[None], torch.tensor(k).float()[None],
                                    (h, w), enc.output_size(h, w))
    assert d_flat.shape[1] == _DEPTH_CHANNELS
    np.testing.assert_allclose(d_flat[0, :3, 3:9, 3:13].reshape(3, -1).mean(1), [0, 0, -1],
                               atol=1e-4)
    np.testing.assert_allclose(d_tilt[0, :3, 3:9, 3:13].reshape(3, -1).mean(1),
                               [0, np.sqrt(0.5), -np.sqrt(0.5)], atol=1e-3)
    out_flat = enc.encode(img, flat[None], k)
    out_tilt = enc.encode(img, tilted[None], k)
    out_none = enc.encode(img)
    assert _cell_distance(out_flat[0, :, 5, 8].numpy(), out_tilt[0, :, 5, 8].numpy()) > 0.5
    assert _cell_distance(out_flat[0, :, 5, 8].numpy(), out_none[0, :, 5, 8].numpy()) > 0.5
    # depth at another resolution and with holes still works; a list may skip frames
    half = flat[::2, ::2].copy()
    half[:4] = 0
    out = enc.encode(np.repeat(img, 2, 0), [half, None], k)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[1], out_none[0])
    torch.testing.assert_close(out[0, :, 6:, :], out_flat[0, :, 6:, :], atol=1e-3, rtol=1e-3)


def test_small_frame_on_one_thread_matches_the_default_threads():
    # One thread, as in a per-scene worker (Ray sets OMP_NUM_THREADS=1): the same features
    # as with torch's default threads. The time per frame is a budget, reported by
    # benchmarks/budgets.py ("encoder_small_frame"), not asserted here.
    enc = HandcraftedEncoder()
    img, depth = _images(1, 180, 240), np.full((1, 180, 240), 2.0, np.float32)
    want = enc.encode(img, depth)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        got = enc.encode(img, depth)
    finally:
        torch.set_num_threads(threads)
    assert got.shape == (1, enc.dim) + enc.output_size(180, 240)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_protocol_is_abstract_and_subclassable():
    with pytest.raises(TypeError):
        PixelEncoder()

    class Mean(PixelEncoder):
        name, dim, stride = "mean", 3, 2

        def encode(self, images, depths=None, intrinsics=None):
            x = to_image_tensor(images)
            return torch.nn.functional.avg_pool2d(x, self.stride)

    enc = Mean()
    assert enc.encode(_images(1, 8, 10)).shape == (1, 3) + enc.output_size(8, 10)
    assert isinstance(HandcraftedEncoder(), PixelEncoder)


def test_clear_errors_on_bad_input():
    enc = HandcraftedEncoder(dim=16)
    with pytest.raises(InputError, match=r"add a batch axis"):
        enc.encode(_images(1)[0])
    with pytest.raises(InputError, match="numpy images must be uint8"):
        enc.encode(_images(1).astype(np.float32))
    with pytest.raises(InputError, match=r"must lie in \[0, 1\]"):
        enc.encode(torch.full((1, 3, 8, 8), 255.0))
    with pytest.raises(InputError, match=r"float images must have shape \(B, 3, H, W\)"):
        enc.encode(torch.zeros(1, 8, 8, 3))
    with pytest.raises(InputError, match="smaller than the encoder's stride"):
        enc.encode(_images(1, 2, 2))
    with pytest.raises(InputError, match="2 depth maps for 1 images"):
        enc.encode(_images(1), [None, None])
    with pytest.raises(InputError, match=r"depths: expected shape \(1, H_d, W_d\)"):
        enc.encode(_images(1), np.ones((2, 48, 64), np.float32))
    with pytest.raises(InputError, match="intrinsics: expected shape"):
        enc.encode(_images(1), np.ones((1, 48, 64), np.float32), np.eye(2))
    with pytest.raises(InputError, match="dim"):
        HandcraftedEncoder(dim=0)
    with pytest.raises(InputError, match="scales"):
        HandcraftedEncoder(scales=(2,))
    with pytest.raises(InputError, match="block_weights"):
        HandcraftedEncoder(block_weights=(1.0, 1.0))
    with pytest.raises(InputError, match="random_state"):
        HandcraftedEncoder(random_state=None)
