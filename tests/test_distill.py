"""Distillation: the voxel-level loss, the training loop, seeding and resume, augmentation."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from logosp.exceptions import InputError
from logosp.models import Res16FPN18
from logosp.training import (
    ELASTIC_INDOOR,
    Augmentation,
    DistillItem,
    augment_points,
    distill,
    distillation_loss,
    prepare_distill_batch,
)
from logosp.training._loop import poly_lambda


def _scene(n=1500, seed=0, dim=16):
    """A tiny room corner whose target features depend on the colour (learnable from input)."""
    rng = np.random.default_rng(seed)
    k = n // 3
    u = rng.random((n, 2)) * 1.5
    xyz = np.concatenate(
        [np.c_[u[:k, 0], u[:k, 1], np.zeros(k)], np.c_[u[k : 2 * k, 0], np.zeros(k), u[k : 2 * k, 1]],
         np.c_[np.zeros(n - 2 * k), u[2 * k :, 0], u[2 * k :, 1]]]
    ).astype(np.float32)
    part = np.repeat(np.arange(3), [k, k, n - 2 * k])
    palette = np.array([[200, 30, 30], [30, 200, 30], [30, 30, 200]], np.uint8)
    rgb = palette[part]
    basis = rng.standard_normal((3, dim)).astype(np.float32)
    target = (basis[part] + 0.1 * rng.standard_normal((n, dim))).astype(np.float16)
    has_view = rng.random(n) < 0.8
    return DistillItem(xyz=xyz, target=target, has_view=has_view, rgb=rgb, name=f"s{seed}")


def test_voxel_level_loss_equals_the_per_point_loss():
    items = [_scene(seed=0), _scene(seed=1)]
    batch = prepare_distill_batch(items, random_state=0)
    feats = torch.randn(batch.voxels.n_voxels, 16, dtype=torch.float32, requires_grad=True)
    loss = distillation_loss(feats, batch)
    target = torch.from_numpy(np.concatenate([it.target for it in items]).astype(np.float32))
    view = torch.from_numpy(np.concatenate([it.has_view for it in items]))
    per_point = 1 - F.cosine_similarity(batch.voxels.to_points(feats), target, dim=1)
    ref = per_point[view].mean()
    torch.testing.assert_close(loss, ref, rtol=1e-5, atol=1e-6)
    g1, = torch.autograd.grad(loss, feats)
    g2, = torch.autograd.grad(ref, feats)
    torch.testing.assert_close(g1, g2, rtol=1e-4, atol=1e-7)
    assert batch.n_viewed == int(view.sum())


def test_loss_without_any_view_is_zero():
    it = _scene()
    it = DistillItem(xyz=it.xyz, target=it.target, has_view=np.zeros(len(it.xyz), bool), rgb=it.rgb)
    batch = prepare_distill_batch([it], random_state=0)
    assert float(distillation_loss(torch.randn(batch.voxels.n_voxels, 16), batch)) == 0.0


def test_a_few_distillation_steps_reduce_the_loss():
    torch.manual_seed(0)
    net = Res16FPN18(out_channels=16)
    hist = distill(net, [_scene(seed=0), _scene(seed=1)], epochs=12, batch_size=1, random_state=0,
                   show_progress=False)
    losses = [h["loss"] for h in hist]
    assert losses[-1] < 0.5 * losses[0], losses
    assert all(math.isfinite(x) for x in losses)
    # PolyLR decays the learning rate every step.
    assert hist[-1]["lr"] < hist[0]["lr"] < 1e-3


def test_distillation_is_deterministic_and_resumable():
    scenes = [_scene(n=600, seed=s) for s in range(3)]

    def run(epochs_parts):
        torch.manual_seed(0)
        net = Res16FPN18(out_channels=16)
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, poly_lambda(4 * 2))
        hist = []
        start = 0
        for stop in epochs_parts:
            if start:  # simulate a restart from a checkpoint
                state = {"model": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict()}
                torch.manual_seed(999)
                net = Res16FPN18(out_channels=16)
                net.load_state_dict(state["model"])
                opt = torch.optim.Adam(net.parameters(), lr=1e-3)
                sched = torch.optim.lr_scheduler.LambdaLR(opt, poly_lambda(4 * 2))
                # Build the scheduler first: its constructor resets the lr, the loads restore it.
                opt.load_state_dict(state["opt"])
                sched.load_state_dict(state["sched"])
            hist += distill(net, scenes, epochs=4, batch_size=2, random_state=7, start_epoch=start,
                            end_epoch=stop, optimizer=opt, scheduler=sched, show_progress=False)
            start = stop
        return hist, net

    h1, n1 = run([4])
    h2, n2 = run([2, 4])
    assert [h["loss"] for h in h1] == [h["loss"] for h in h2]
    for (k, a), b in zip(n1.state_dict().items(), n2.state_dict().values()):
        assert torch.equal(a, b), k


def test_different_seeds_give_different_augmentations():
    it = _scene()
    b0 = prepare_distill_batch([it], random_state=0)
    b1 = prepare_distill_batch([it], random_state=1)
    b0b = prepare_distill_batch([it], random_state=0)
    assert torch.equal(b0.voxels.coords, b0b.voxels.coords)
    assert not (b0.voxels.n_voxels == b1.voxels.n_voxels and torch.equal(b0.voxels.coords, b1.voxels.coords))


def test_poly_schedule_matches_the_authors_formula():
    f = poly_lambda(100, 0.9)
    assert f(0) == 1.0
    assert f(50) == pytest.approx((1 - 50 / 101) ** 0.9)
    assert f(1000) == 0.0


def test_distill_validation():
    net = Res16FPN18(out_channels=16)
    with pytest.raises(InputError, match="training split is empty"):
        distill(net, [], epochs=1)
    with pytest.raises(InputError, match="epochs"):
        distill(net, [_scene()], epochs=0)
    with pytest.raises(InputError, match="input_mode"):
        distill(net, [_scene()], epochs=1, input_mode="depth")
    with pytest.raises(InputError, match="has_view must be a bool"):
        DistillItem(xyz=np.zeros((3, 3), np.float32), target=np.zeros((3, 4), np.float32), has_view=np.ones(3))
    with pytest.raises(InputError, match="target must be"):
        DistillItem(xyz=np.zeros((3, 3), np.float32), target=np.zeros((2, 4), np.float32), has_view=np.ones(3, bool))
    it = DistillItem(xyz=np.zeros((3, 3), np.float32), target=np.zeros((3, 4), np.float32), has_view=np.ones(3, bool))
    with pytest.raises(InputError, match="needs colours"):
        prepare_distill_batch([it])
    b = prepare_distill_batch([it], input_mode="xyz")
    with pytest.raises(InputError, match="voxel_feats: expected shape"):
        distillation_loss(torch.zeros(b.voxels.n_voxels, 5), b)


# --- augmentation -----------------------------------------------------------------------------


def test_augmentation_is_seeded_and_rigid_up_to_scale():
    xyz = np.random.default_rng(0).random((500, 3)).astype(np.float32) * 3
    a1 = augment_points(xyz, random_state=5)
    a2 = augment_points(xyz, random_state=np.random.default_rng(5))
    assert np.array_equal(a1, a2)
    assert not np.allclose(a1, augment_points(xyz, random_state=6))
    # Rotation + translation + isotropic scale: distance ratios are preserved.
    d0 = np.linalg.norm(xyz[1:] - xyz[:-1], axis=1)
    d1 = np.linalg.norm(a1[1:] - a1[:-1], axis=1)
    ratio = d1 / d0
    assert np.allclose(ratio, ratio.mean(), rtol=1e-4) and 0.9 <= ratio.mean() <= 1.1
    assert np.allclose(a1[:, :2].mean(0), 0, atol=1e-4)  # x and y re-centred


def test_augmentation_keeps_the_vertical_nearly_vertical():
    # Tilts are at most pi/32 about x and y: the z axis moves by at most ~ 2 * pi/32.
    pts = np.array([[0, 0, 0], [0, 0, 1]], np.float32)
    for seed in range(20):
        a = augment_points(pts, Augmentation(translation=0, scale_range=(1, 1)), random_state=seed)
        v = a[1] - a[0]
        assert math.acos(v[2] / np.linalg.norm(v)) <= 2 * math.pi / 32 + 1e-6


def test_flips_and_elastic_distortion():
    xyz = np.random.default_rng(0).random((400, 3)).astype(np.float32) * 2
    plain = Augmentation(rotation_bounds=None, translation=0, scale_range=(1, 1), recenter=False)
    assert np.allclose(augment_points(xyz, plain, 0), xyz)
    flip = Augmentation(rotation_bounds=None, translation=0, scale_range=(1, 1), recenter=False, flip_p=1.0)
    f = augment_points(xyz, flip, 0)
    assert np.allclose(f, xyz * np.array([-1, -1, 1], np.float32))
    el = Augmentation(rotation_bounds=None, translation=0, scale_range=(1, 1), recenter=False, elastic=ELASTIC_INDOOR)
    e = augment_points(xyz, el, 0)
    disp = e - xyz
    shift = np.linalg.norm(disp, axis=1)
    assert shift.mean() > 0.01 and shift.std() > 0
    # A smooth warp: points closer than 5 cm move almost alike (the authors' magnitudes move
    # points by decimetres overall, so local geometry must survive).
    d = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
    i, j = np.nonzero((d < 0.05) & (d > 0))
    assert len(i) > 0
    assert np.linalg.norm(disp[i] - disp[j], axis=1).mean() < 0.2 * shift.mean()
    assert np.array_equal(e, augment_points(xyz, el, 0))


def test_augmentation_validation():
    with pytest.raises(InputError, match="scale_range"):
        augment_points(np.zeros((2, 3), np.float32), Augmentation(scale_range=(0, 1)))
    with pytest.raises(InputError, match="flip_p"):
        augment_points(np.zeros((2, 3), np.float32), Augmentation(flip_p=2))
    with pytest.raises(InputError, match="xyz: expected a float array"):
        augment_points(np.zeros((2, 2), np.float32))
