"""Segmentation training: cosine-logit cross-entropy, ignore handling, fixed/trained centroids."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from logosp.exceptions import InputError
from logosp.models import Res16FPN18
from logosp.training import (
    SegmentItem,
    balanced_class_weights,
    cosine_logits,
    point_features,
    prepare_segment_batch,
    segmentation_loss,
    train_segmentation,
)


def _scene(n=1200, seed=0, n_classes=3, ignore=0.2):
    rng = np.random.default_rng(seed)
    k = n // 3
    u = rng.random((n, 2)) * 1.5
    xyz = np.concatenate(
        [np.c_[u[:k, 0], u[:k, 1], np.zeros(k)], np.c_[u[k : 2 * k, 0], np.zeros(k), u[k : 2 * k, 1]],
         np.c_[np.zeros(n - 2 * k), u[2 * k :, 0], u[2 * k :, 1]]]
    ).astype(np.float32)
    part = np.repeat(np.arange(3), [k, k, n - 2 * k]) % n_classes
    rgb = np.array([[200, 30, 30], [30, 200, 30], [30, 30, 200]], np.uint8)[np.repeat(np.arange(3), [k, k, n - 2 * k])]
    labels = part.astype(np.int64)
    labels[rng.random(n) < ignore] = -1
    return SegmentItem(xyz=xyz, labels=labels, rgb=rgb, name=f"s{seed}")


def test_cosine_logits_are_scaled_cosines():
    f = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    c = torch.tensor([[2.0, 0.0], [0.0, 3.0]])
    z = cosine_logits(f, c, scale=3.0)
    torch.testing.assert_close(z, torch.tensor([[3.0, 0.0], [3 / 2**0.5, 3 / 2**0.5]]))


def test_voxel_level_loss_equals_per_point_cross_entropy_with_ignore():
    items = [_scene(seed=0), _scene(seed=1)]
    batch = prepare_segment_batch(items, 3, random_state=0)
    feats = torch.randn(batch.voxels.n_voxels, 8, requires_grad=True)
    cent = torch.randn(3, 8)
    loss = segmentation_loss(feats, batch, cent, scale=5.0)
    y = torch.from_numpy(np.concatenate([it.labels for it in items]))
    ref = F.cross_entropy(cosine_logits(batch.voxels.to_points(feats), cent, 5.0), y, ignore_index=-1)
    torch.testing.assert_close(loss, ref, rtol=1e-5, atol=1e-6)
    g1, = torch.autograd.grad(loss, feats)
    g2, = torch.autograd.grad(ref, feats)
    torch.testing.assert_close(g1, g2, rtol=1e-4, atol=1e-7)
    assert batch.n_labelled == int((y >= 0).sum())


def test_class_weighted_loss_equals_weighted_cross_entropy():
    items = [_scene(seed=0), _scene(seed=1)]
    batch = prepare_segment_batch(items, 3, random_state=0)
    feats = torch.randn(batch.voxels.n_voxels, 8, requires_grad=True)
    cent = torch.randn(3, 8)
    w = torch.tensor([0.2, 1.0, 3.0])
    loss = segmentation_loss(feats, batch, cent, scale=5.0, class_weights=w)
    y = torch.from_numpy(np.concatenate([it.labels for it in items]))
    ref = F.cross_entropy(cosine_logits(batch.voxels.to_points(feats), cent, 5.0), y, weight=w,
                          ignore_index=-1)
    torch.testing.assert_close(loss, ref, rtol=1e-5, atol=1e-6)
    g1, = torch.autograd.grad(loss, feats)
    g2, = torch.autograd.grad(ref, feats)
    torch.testing.assert_close(g1, g2, rtol=1e-4, atol=1e-7)
    # All-ones weights are the plain loss.
    torch.testing.assert_close(segmentation_loss(feats, batch, cent, class_weights=torch.ones(3)),
                               segmentation_loss(feats, batch, cent))


def test_balanced_class_weights():
    counts = np.array([900, 100, 0, 400])
    w = balanced_class_weights(counts, power=0.5)
    assert w.dtype == np.float32 and w[2] == 0
    # Mean weight per labelled point is 1, rarer classes weigh more, ratio as the power says.
    assert np.isclose((counts * w).sum(), counts.sum(), rtol=1e-6)
    assert w[1] > w[3] > w[0]
    assert np.isclose(w[1] / w[0], 3.0, rtol=1e-6)
    np.testing.assert_allclose(balanced_class_weights(counts, power=0.0), [1, 1, 0, 1])
    with pytest.raises(InputError, match="power"):
        balanced_class_weights(counts, power=-1)
    with pytest.raises(InputError, match="no labelled point"):
        balanced_class_weights([0, 0])
    with pytest.raises(InputError, match="non-negative"):
        balanced_class_weights([3, -1])


def test_class_weights_shift_training_towards_a_rare_class():
    """A weighted class is fitted better: its training loss falls further than unweighted."""
    it = _scene(seed=0)
    lab = it.labels.copy()
    lab[(lab == 2) & (np.random.default_rng(1).random(len(lab)) < 0.9)] = -1  # class 2 rare
    it = SegmentItem(xyz=it.xyz, labels=lab, rgb=it.rgb, name="rare")
    cent = np.random.default_rng(0).standard_normal((3, 8)).astype(np.float32)
    batch = prepare_segment_batch([it], 3, augmentation=None, random_state=0)
    only_rare = torch.tensor([0.0, 0.0, 1.0])
    rare_loss = {}
    for name, w in (("plain", None), ("weighted", balanced_class_weights(np.bincount(lab[lab >= 0]), 1.0))):
        torch.manual_seed(0)
        net = Res16FPN18(out_channels=8, planes=(8, 8, 16, 16))
        train_segmentation(net, [it], cent, epochs=4, batch_size=1, lr=1e-2, class_weights=w,
                           augmentation=None, random_state=0, show_progress=False)
        net.eval()
        with torch.no_grad():
            rare_loss[name] = float(segmentation_loss(net(batch.inputs), batch,
                                                      torch.from_numpy(cent), class_weights=only_rare))
    assert rare_loss["weighted"] < rare_loss["plain"], rare_loss


def test_training_lowers_the_loss_and_keeps_fixed_centroids_fixed():
    torch.manual_seed(0)
    net = Res16FPN18(out_channels=8)
    cent = np.random.default_rng(0).standard_normal((3, 8)).astype(np.float32)
    res = train_segmentation(net, [_scene(seed=0), _scene(seed=1)], cent, epochs=8, batch_size=1, lr=1e-3,
                             random_state=0, show_progress=False)
    losses = [h["loss"] for h in res.history]
    assert losses[-1] < 0.7 * losses[0], losses
    torch.testing.assert_close(res.centroids, F.normalize(torch.from_numpy(cent), dim=1))
    assert res.history[-1]["lr"] == 1e-3  # paper: constant learning rate


def test_authors_code_variant_trains_the_centroids_with_poly_schedule():
    torch.manual_seed(0)
    net = Res16FPN18(out_channels=8)
    cent = np.random.default_rng(0).standard_normal((3, 8)).astype(np.float32)
    res = train_segmentation(net, [_scene(seed=0)], cent, epochs=3, batch_size=1, lr=1e-3, train_centroids=True,
                             schedule="poly", scale=3.0, random_state=0, show_progress=False)
    assert not torch.allclose(res.centroids, F.normalize(torch.from_numpy(cent), dim=1))
    assert res.history[-1]["lr"] < 1e-3


def test_res16fpn_cosine_logits_equal_those_of_its_features():
    """The fused path (logits in the hidden width) gives the plain path's values and
    gradients, also with a large head bias."""
    torch.manual_seed(0)
    net = Res16FPN18(out_channels=16, planes=(8, 8, 16, 16))
    torch.nn.init.normal_(net.head.bias, std=0.5)
    batch = prepare_segment_batch([_scene(seed=0)], 3, random_state=0)
    grads = []
    for fused in (False, True):
        net.zero_grad()
        cent = torch.randn(3, 16, generator=torch.Generator().manual_seed(1), requires_grad=True)
        if fused:
            z = net(batch.inputs, cosine_to=cent, scale=5.0)
        else:
            z = cosine_logits(net(batch.inputs), cent, 5.0)
        (z ** 2).sum().backward()
        grads.append((z.detach(), cent.grad, [p.grad.clone() for p in net.parameters()]))
    (z0, c0, p0), (z1, c1, p1) = grads
    torch.testing.assert_close(z1, z0, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(c1, c0, rtol=1e-3, atol=1e-5)
    for a, b in zip(p0, p1):  # float32 rounding differs: compare at each tensor's scale
        assert float((b - a).abs().max()) <= 1e-3 * float(a.abs().max()) + 1e-7
    with pytest.raises(InputError, match="cosine_to"):
        net(batch.inputs, cosine_to=torch.ones(3, 8))


def test_a_given_centroid_parameter_is_trained_in_place():
    torch.manual_seed(0)
    net = Res16FPN18(out_channels=8)
    cent = torch.nn.Parameter(F.normalize(torch.randn(3, 8), dim=1))
    start = cent.detach().clone()
    opt = torch.optim.Adam(list(net.parameters()) + [cent], lr=1e-2)
    res = train_segmentation(net, [_scene(seed=0)], cent, epochs=2, batch_size=1, train_centroids=True,
                             optimizer=opt, random_state=0, show_progress=False)
    assert not torch.allclose(cent.detach(), start)
    torch.testing.assert_close(res.centroids, F.normalize(cent.detach(), dim=1))


def test_point_features_are_per_point_and_restore_the_mode():
    torch.manual_seed(0)
    net = Res16FPN18(out_channels=8).train()
    it = _scene()
    f = point_features(net, it.xyz, it.rgb)
    assert f.shape == (len(it.xyz), 8) and f.dtype == np.float32
    assert net.training
    assert np.array_equal(f, point_features(net, it.xyz, it.rgb))  # eval mode: deterministic


def test_segmentation_validation():
    net = Res16FPN18(out_channels=8)
    it = _scene()
    with pytest.raises(InputError, match="only 2 centroids"):
        train_segmentation(net, [it], np.ones((2, 8), np.float32), epochs=1, show_progress=False)
    with pytest.raises(InputError, match="schedule"):
        train_segmentation(net, [it], np.ones((3, 8), np.float32), epochs=1, schedule="cosine")
    with pytest.raises(InputError, match="centroids: expected"):
        train_segmentation(net, [it], np.ones(8, np.float32), epochs=1)
    with pytest.raises(InputError, match="labels must be >= -1"):
        SegmentItem(xyz=it.xyz, labels=np.full(len(it.xyz), -2), rgb=it.rgb)
    with pytest.raises(InputError, match="training split is empty"):
        train_segmentation(net, [], np.ones((3, 8), np.float32), epochs=1)
    with pytest.raises(InputError, match="class_weights: expected 3"):
        train_segmentation(net, [it], np.ones((3, 8), np.float32), epochs=1, class_weights=[1.0, 2.0])


def _ddp_rank(rank, world, port, out):
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        torch.set_num_threads(1)
        torch.manual_seed(0)
        net = torch.nn.parallel.DistributedDataParallel(Res16FPN18(out_channels=8, planes=(8, 8, 16, 16)))
        cent = np.random.default_rng(0).standard_normal((3, 8)).astype(np.float32)
        # Different scenes per rank: without the all-reduce the classifiers would diverge.
        res = train_segmentation(net, [_scene(seed=rank)], cent, epochs=2, batch_size=1, lr=1e-2,
                                 train_centroids=True, random_state=0, show_progress=False)
        torch.save(res.centroids, f"{out}/c{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_trained_centroids_stay_equal_across_ddp_ranks(tmp_path):
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_ddp_rank, args=(2, port, str(tmp_path)), nprocs=2, join=True)
    c0, c1 = (torch.load(tmp_path / f"c{r}.pt") for r in range(2))
    torch.testing.assert_close(c0, c1, rtol=0, atol=0)
    start = F.normalize(torch.from_numpy(np.random.default_rng(0).standard_normal((3, 8)).astype(np.float32)), dim=1)
    assert not torch.allclose(c0, start)
