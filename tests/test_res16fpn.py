"""Res16FPN18: architecture, output shapes per voxel and per point, interpolation, voxelisation."""

from pathlib import Path

import numpy as np
import pytest
from conftest import require_shared
import torch

from logosp.exceptions import InputError
from logosp.models import Res16FPN18, SparseTensor, voxelize, voxelize_scenes

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _blob(n=600, seed=0, size=1.5):
    rng = np.random.default_rng(seed)
    return (rng.random((n, 3)) * size).astype(np.float32)


def test_parameter_count_matches_the_authors_architecture():
    net = Res16FPN18()
    k5, k3, k2 = 125, 27, 8
    expected = k5 * 3 * 32 + 2 * 32  # stem conv + BN
    width = 32
    for p in (32, 64, 128, 256):
        expected += k2 * width * width + 2 * width  # stride-2 conv + BN
        expected += k3 * width * p + 2 * p + k3 * p * p + 2 * p  # first BasicBlock
        if width != p:
            expected += width * p + 2 * p  # 1x1 shortcut + BN
        expected += 2 * (k3 * p * p + 2 * p)  # second BasicBlock
        expected += p * 128  # lateral, no bias
        width = p
    expected += 128 * 384 + 384  # head
    assert sum(p.numel() for p in net.parameters()) == expected


def test_output_shapes_per_voxel_and_per_point_for_a_batch():
    a, b = _blob(seed=0), _blob(n=400, seed=1)
    v = voxelize_scenes([a, b], 0.05)
    net = Res16FPN18()
    out = net(v.sparse_tensor(torch.zeros(v.n_voxels, 3)))
    assert out.shape == (v.n_voxels, 384)
    pts = v.to_points(out)
    assert pts.shape == (1000, 384)
    assert v.point_batch[:600].eq(0).all() and v.point_batch[600:].eq(1).all()
    h = net.forward_hidden(v.sparse_tensor(torch.zeros(v.n_voxels, 3)))
    assert h.shape == (v.n_voxels, 128)


def test_scenes_in_a_batch_do_not_interact():
    torch.manual_seed(0)
    net = Res16FPN18().eval()
    a, b = _blob(seed=2), _blob(seed=3)
    rng = np.random.default_rng(0)
    fa, fb = rng.random((600, 3), dtype=np.float32), rng.random((600, 3), dtype=np.float32)
    va = voxelize(a, 0.05)
    alone = va.to_points(net(va.sparse_tensor(va.mean(torch.from_numpy(fa)))))
    vab = voxelize_scenes([a, b], 0.05)
    both = vab.to_points(net(vab.sparse_tensor(vab.mean(torch.from_numpy(np.concatenate([fa, fb]))))))
    torch.testing.assert_close(both[:600], alone, rtol=1e-4, atol=1e-5)


def test_translation_by_the_coarsest_stride_gives_the_same_output():
    torch.manual_seed(0)
    net = Res16FPN18().eval()
    xyz = _blob(seed=4)
    f = torch.from_numpy(np.random.default_rng(1).random((600, 3), dtype=np.float32))
    v1 = voxelize(xyz, 0.05)
    v2 = voxelize(xyz + np.float32(0.05 * 16 * 3), 0.05)  # 3 stride-16 cells along every axis
    assert v1.n_voxels == v2.n_voxels
    o1 = v1.to_points(net(v1.sparse_tensor(v1.mean(f))))
    o2 = v2.to_points(net(v2.sparse_tensor(v2.mean(f))))
    torch.testing.assert_close(o1, o2, rtol=1e-4, atol=1e-5)


def test_every_parameter_gets_a_gradient():
    v = voxelize(_blob(seed=5), 0.05)
    net = Res16FPN18()
    x = v.sparse_tensor(v.mean(torch.rand(600, 3, generator=torch.Generator().manual_seed(0))))
    net(x).square().mean().backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing


def test_same_seed_same_network_and_output():
    v = voxelize(_blob(seed=6), 0.05)
    x = torch.rand(v.n_voxels, 3, generator=torch.Generator().manual_seed(0))
    outs = []
    for _ in range(2):
        torch.manual_seed(123)
        net = Res16FPN18()
        outs.append(net(v.sparse_tensor(x)))
    assert torch.equal(outs[0], outs[1])


def test_interpolation_reproduces_constant_and_linear_fields():
    # A full 12^3 block: every interior fine voxel has all eight coarse neighbours.
    g = torch.stack(torch.meshgrid(*[torch.arange(12)] * 3, indexing="ij"), -1).reshape(-1, 3)
    coords = torch.cat([torch.zeros(len(g), 1, dtype=torch.int64), g], 1)
    m = SparseTensor(torch.zeros(len(g), 1), coords).manager
    for s in (2, 4):
        idx, w = m.interpolation(s)
        torch.testing.assert_close(w.sum(1), torch.ones(len(g)))
        coarse = m.coords(s)
        centre = coarse[:, 1:].double() + s / 2.0
        field = centre @ torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)  # linear in position
        vals = torch.where(idx >= 0, field[idx.clamp(min=0)], torch.zeros((), dtype=torch.float64))
        interp = (vals * w.double()).sum(1)
        fine_centre = coords[:, 1:].double() + 0.5
        truth = fine_centre @ torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
        interior = ((fine_centre > s / 2) & (fine_centre < 12 - s / 2)).all(1)
        assert bool((idx[interior] >= 0).all())
        torch.testing.assert_close(interp[interior], truth[interior])


def test_upsampling_matrix_matches_the_per_level_weights():
    v = voxelize(_blob(seed=7), 0.05)
    m = v.sparse_tensor(torch.zeros(v.n_voxels, 1)).manager
    S, S_coo = m.upsampling_matrix((2, 4))
    dense = S.to_dense()
    # the backward pass's COO form: the same matrix
    torch.testing.assert_close(S_coo.to_dense(), dense, rtol=0, atol=0)
    n2 = m.coords(2).shape[0]
    for s, off in ((2, 0), (4, n2)):
        idx, w = m.interpolation(s)
        ref = torch.zeros(v.n_voxels, m.coords(s).shape[0])
        keep = idx >= 0
        ref[torch.arange(v.n_voxels)[:, None].expand_as(idx)[keep], idx[keep]] = w[keep]
        block = dense[:, off : off + m.coords(s).shape[0]]
        torch.testing.assert_close(block, ref)


def test_input_validation():
    net = Res16FPN18()
    v = voxelize(_blob(n=50), 0.05)
    with pytest.raises(InputError, match="expected 3 input channels"):
        net(v.sparse_tensor(torch.zeros(v.n_voxels, 4)))
    with pytest.raises(InputError, match="SparseTensor"):
        net(torch.zeros(3, 3))
    with pytest.raises(InputError, match="four stages"):
        Res16FPN18(planes=(32, 64))


# --- voxelisation -----------------------------------------------------------------------------


def test_voxelize_round_trip_and_means():
    rng = np.random.default_rng(0)
    xyz = (rng.random((2000, 3)) * 2 - 1).astype(np.float32)
    v = voxelize(xyz, 0.1)
    assert int(v.counts.sum()) == 2000
    assert torch.equal(torch.bincount(v.point_to_voxel, minlength=v.n_voxels), v.counts)
    # Every point lies inside its voxel.
    lo = v.coords[v.point_to_voxel, 1:].double() * 0.1
    p = torch.from_numpy(xyz).double()
    assert bool(((p >= lo - 1e-9) & (p < lo + 0.1 + 1e-9)).all())
    # Unique, sorted coordinates.
    assert torch.equal(torch.unique(v.coords, dim=0), v.coords)
    vals = torch.from_numpy(rng.random((2000, 2)))
    means = v.mean(vals)
    ref = torch.zeros(v.n_voxels, 2, dtype=torch.float64).index_add_(0, v.point_to_voxel, vals) / v.counts[:, None]
    torch.testing.assert_close(means, ref)
    # Voxel -> points -> voxels is the identity on per-voxel values.
    torch.testing.assert_close(v.mean(v.to_points(means)), means)


def test_voxelize_validation():
    with pytest.raises(InputError, match=r"xyz: expected shape \(n_points, 3\)"):
        voxelize(np.zeros((4, 2), np.float32), 0.05)
    with pytest.raises(InputError, match="voxel_size"):
        voxelize(np.zeros((4, 3), np.float32), 0.0)
    with pytest.raises(InputError, match="NaN"):
        voxelize(np.full((4, 3), np.nan, np.float32), 0.05)
    with pytest.raises(InputError, match="centre the scene"):
        voxelize(np.full((4, 3), 5000.0, np.float32), 0.05)
    with pytest.raises(InputError, match="non-empty list"):
        voxelize_scenes([], 0.05)
    v = voxelize(np.zeros((4, 3), np.float32), 0.05)
    with pytest.raises(InputError, match="values: expected"):
        v.mean(torch.zeros(3, 1))


def test_voxelize_real_scannet_scan_at_5cm():
    path = DATA / "scannet" / "scene0000_00" / "vert.npy"
    if not path.exists():
        require_shared("scannet", "scene0000_00", "vert.npy")
    vert = np.load(path)
    xyz = vert[:, :3] - vert[:, :3].mean(0)
    v = voxelize(xyz, 0.05)
    # A real scan is a surface: far fewer voxels than points, but a sizeable fraction.
    assert 0.3 * len(xyz) < v.n_voxels < len(xyz)
    assert int(v.counts.sum()) == len(xyz)
    rgb = v.mean(torch.from_numpy(vert[:, 3:6].astype(np.float32)) / 255 - 0.5)
    assert rgb.shape == (v.n_voxels, 3) and float(rgb.abs().max()) <= 0.5
    m = v.sparse_tensor(rgb).manager
    # Each stride-2 level has fewer sites than the one below it.
    sizes = [m.coords(s).shape[0] for s in (1, 2, 4, 8, 16)]
    assert sizes == sorted(sizes, reverse=True) and sizes[-1] > 0


def test_fused_distillation_dots_equal_the_loss_on_the_384d_output():
    # Res16FPN18(x, dot_with=T) gives (f . T) / |f| per voxel in the hidden width: the same
    # distillation loss and gradients as the 384-d output through distillation_loss.
    from logosp.training import DistillItem, cosine_loss, distillation_loss, prepare_distill_batch

    rng = np.random.default_rng(3)
    xyz = _blob(800, seed=3)
    item = DistillItem(xyz=xyz, rgb=rng.integers(0, 255, (800, 3), dtype=np.uint8),
                       target=rng.standard_normal((800, 384)).astype(np.float16), has_view=rng.random(800) > 0.3)
    batch = prepare_distill_batch([item], random_state=0)
    torch.manual_seed(0)
    net = Res16FPN18(planes=(16, 32, 64, 128))
    torch.nn.init.normal_(net.head.bias, std=0.3)  # a bias outside the head's column space matters
    ref = distillation_loss(net(batch.inputs), batch)
    ref.backward()
    ref_grads = [p.grad.clone() for p in net.parameters()]
    net.zero_grad()
    dots = net(batch.inputs, dot_with=batch.target_sum)
    assert dots.shape == (batch.voxels.n_voxels,)
    loss = cosine_loss(dots, batch)
    loss.backward()
    torch.testing.assert_close(loss, ref, rtol=1e-5, atol=1e-6)
    for p, g in zip(net.parameters(), ref_grads):
        torch.testing.assert_close(p.grad, g, rtol=1e-3, atol=1e-6 * float(g.abs().max()) + 1e-9)
    with pytest.raises(InputError, match="dot_with: expected shape"):
        net(batch.inputs, dot_with=batch.target_sum[:-1])
    with pytest.raises(InputError, match="give one of them, not both"):
        net(batch.inputs, cosine_to=torch.randn(4, 384), dot_with=batch.target_sum)


def test_upsampling_gradient_is_the_transpose_product():
    from logosp.models.res16fpn import _Upsample

    v = voxelize(_blob(seed=3), 0.05)
    m = v.sparse_tensor(torch.zeros(v.n_voxels, 1)).manager
    S, S_coo = m.upsampling_matrix((2, 4, 8))
    G = torch.randn(S.shape[1], 5, dtype=torch.float64, requires_grad=True)
    grad = torch.randn(S.shape[0], 5, dtype=torch.float64)
    out = _Upsample.apply(G, S.to(torch.float64), S_coo.to(torch.float64))
    out.backward(grad)
    dense = S.to_dense().double()
    torch.testing.assert_close(out, dense @ G.detach())
    torch.testing.assert_close(G.grad, dense.t() @ grad)
