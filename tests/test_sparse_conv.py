"""Sparse convolutions against dense conv3d on a small grid: values and gradients."""

import pytest
import torch
import torch.nn.functional as F

from logosp.exceptions import InputError
from logosp.models import SparseConv3d, SparseTensor
from logosp.models.sparse import kernel_offsets

G = 8  # grid side


def _random_sites(n_batch=2, density=0.3, seed=0, side=G):
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand((n_batch, side, side, side), generator=g) < density
    coords = mask.nonzero()  # (n, 4): batch, x, y, z
    return coords, mask


def _dense(coords, feats, side=G, n_batch=2):
    d = torch.zeros(n_batch, feats.shape[1], side, side, side, dtype=feats.dtype)
    d[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]] = feats
    return d


def _read(dense, coords, stride=1):
    c = coords.clone()
    c[:, 1:] //= stride
    return dense[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]]


def _dense_weight(conv, transposed=False):
    k = conv.kernel_size
    w = conv.weight.detach().reshape(k, k, k, conv.in_channels, conv.out_channels)
    if transposed:  # conv_transpose3d weight: (C_in, C_out, k, k, k)
        return w.permute(3, 4, 0, 1, 2).contiguous()
    return w.permute(4, 3, 0, 1, 2).contiguous()  # conv3d weight: (C_out, C_in, k, k, k)


def test_kernel_offsets_order_matches_dense_taps():
    off = kernel_offsets(3)
    assert off.shape == (27, 3)
    assert off[0].tolist() == [-1, -1, -1] and off[13].tolist() == [0, 0, 0] and off[26].tolist() == [1, 1, 1]
    assert off[1].tolist() == [-1, -1, 0]  # last axis fastest, as w[..., i, j, l]
    assert kernel_offsets(2)[7].tolist() == [1, 1, 1]
    assert kernel_offsets(3, dilation=2)[0].tolist() == [-2, -2, -2]


@pytest.mark.parametrize("algorithm", ["gather", "pairs"])
@pytest.mark.parametrize("kernel_size,dilation", [(3, 1), (5, 1), (3, 2)])
def test_submanifold_matches_dense_on_active_sites(algorithm, kernel_size, dilation):
    torch.manual_seed(0)
    coords, _ = _random_sites()
    feats = torch.randn(len(coords), 3, dtype=torch.float64, requires_grad=True)
    conv = SparseConv3d(3, 4, kernel_size, dilation=dilation, bias=True, algorithm=algorithm).double()
    out = conv(SparseTensor(feats, coords))
    assert out.stride == 1 and torch.equal(out.coords, SparseTensor(feats, coords).coords)

    dfeats = feats.detach().clone().requires_grad_(True)
    w = _dense_weight(conv).requires_grad_(True)
    b = conv.bias.detach().clone().requires_grad_(True)
    ref = F.conv3d(_dense(coords, dfeats), w, b, padding=dilation * (kernel_size // 2), dilation=dilation)
    # Sparse output rows follow the manager's sorted order; map back through coords.
    ref_at = _read(ref, out.coords)
    torch.testing.assert_close(out.feats, ref_at)

    g = torch.randn_like(ref_at)
    (out.feats * g).sum().backward()
    (ref_at * g).sum().backward()
    torch.testing.assert_close(feats.grad, dfeats.grad)
    k = kernel_size
    gw = w.grad.permute(2, 3, 4, 1, 0).reshape(k**3, 3, 4)
    torch.testing.assert_close(conv.weight.grad, gw)
    torch.testing.assert_close(conv.bias.grad, b.grad)


@pytest.mark.parametrize("algorithm", ["gather", "pairs"])
@pytest.mark.parametrize("kernel_size", [2, 3])
def test_strided_matches_dense_strided_at_output_sites(algorithm, kernel_size):
    torch.manual_seed(1)
    coords, _ = _random_sites(seed=1)
    feats = torch.randn(len(coords), 2, dtype=torch.float64, requires_grad=True)
    conv = SparseConv3d(2, 3, kernel_size, stride=2, algorithm=algorithm).double()
    out = conv(SparseTensor(feats, coords))
    assert out.stride == 2
    expected_sites = torch.unique(torch.cat([coords[:, :1], coords[:, 1:] // 2 * 2], 1), dim=0)
    assert torch.equal(out.coords, expected_sites)

    dfeats = feats.detach().clone().requires_grad_(True)
    w = _dense_weight(conv).requires_grad_(True)
    pad = kernel_size // 2 if kernel_size % 2 else 0
    ref = F.conv3d(_dense(coords, dfeats), w, stride=2, padding=pad)
    ref_at = _read(ref, out.coords, stride=2)
    torch.testing.assert_close(out.feats, ref_at)

    g = torch.randn_like(ref_at)
    (out.feats * g).sum().backward()
    (ref_at * g).sum().backward()
    torch.testing.assert_close(feats.grad, dfeats.grad)
    gw = w.grad.permute(2, 3, 4, 1, 0).reshape(kernel_size**3, 2, 3)
    torch.testing.assert_close(conv.weight.grad, gw)


@pytest.mark.parametrize("algorithm", ["gather", "pairs"])
@pytest.mark.parametrize("kernel_size", [2, 3])
def test_transposed_matches_dense_transposed_at_fine_sites(algorithm, kernel_size):
    torch.manual_seed(2)
    coords, _ = _random_sites(seed=2)
    x = SparseTensor(torch.zeros(len(coords), 1, dtype=torch.float64), coords)
    down = SparseConv3d(1, 1, 2, stride=2).double()(x)  # only for its stride-2 sites
    coarse = torch.randn(down.feats.shape[0], 3, dtype=torch.float64, requires_grad=True)
    up = SparseConv3d(3, 2, kernel_size, stride=2, transposed=True, algorithm=algorithm).double()
    out = up(down.replace(coarse))
    assert out.stride == 1 and torch.equal(out.coords, x.coords)

    dcoarse = coarse.detach().clone().requires_grad_(True)
    w = _dense_weight(up, transposed=True).requires_grad_(True)
    half = G // 2
    cc = down.coords.clone()
    cc[:, 1:] //= 2
    dense_in = torch.zeros(2, 3, half, half, half, dtype=torch.float64)
    dense_in[cc[:, 0], :, cc[:, 1], cc[:, 2], cc[:, 3]] = dcoarse
    if kernel_size % 2:
        ref = F.conv_transpose3d(dense_in, w, stride=2, padding=1, output_padding=1)
    else:
        ref = F.conv_transpose3d(dense_in, w, stride=2)
    ref_at = _read(ref, out.coords)
    torch.testing.assert_close(out.feats, ref_at)

    g = torch.randn_like(ref_at)
    (out.feats * g).sum().backward()
    (ref_at * g).sum().backward()
    torch.testing.assert_close(coarse.grad, dcoarse.grad)
    gw = w.grad.permute(2, 3, 4, 0, 1).reshape(kernel_size**3, 3, 2)
    torch.testing.assert_close(up.weight.grad, gw)


@pytest.mark.parametrize("algorithm", ["gather", "pairs"])
def test_gradcheck_float64(algorithm):
    # "pairs" on a submanifold map takes its input gradient from the mirrored taps (the same
    # product with flipped, transposed weights): checked against finite differences here.
    coords, _ = _random_sites(n_batch=1, density=0.2, seed=3, side=5)
    feats = torch.randn(len(coords), 2, dtype=torch.float64, requires_grad=True)
    conv = SparseConv3d(2, 3, 3).double()
    x = SparseTensor(feats, coords)
    assert x.manager.kernel_map(1, 1, 3, 1).mirrored
    assert torch.autograd.gradcheck(lambda f, w: _applied(f, w, x, algorithm), (feats, conv.weight))


def _applied(f, w, x, algorithm):
    from logosp.models.conv import sparse_conv

    km = x.manager.kernel_map(1, 1, 3, 1)
    return sparse_conv(f, w, km, transposed=False, algorithm=algorithm)


def test_sorted_key_lookup_matches_dense_grid(monkeypatch):
    import logosp.models.sparse as sp

    coords, _ = _random_sites(seed=4)
    feats = torch.randn(len(coords), 3)
    conv = SparseConv3d(3, 4, 3)
    a = conv(SparseTensor(feats, coords)).feats
    monkeypatch.setattr(sp, "_DENSE_MAX_CELLS", 0)  # force the searchsorted path
    monkeypatch.setattr(sp, "_DENSE_CELLS_PER_VOXEL", 0)
    x = SparseTensor(feats, coords)
    assert not x.manager.lookup(1).dense
    torch.testing.assert_close(conv(x).feats, a)


def test_whole_network_is_the_same_with_sorted_key_lookups(monkeypatch):
    import logosp.models.sparse as sp
    from logosp.models import Res16FPN18

    coords, _ = _random_sites(seed=7, side=20, density=0.05)
    feats = torch.randn(len(coords), 3)
    torch.manual_seed(0)
    net = Res16FPN18().eval()
    a = net(SparseTensor(feats, coords))
    monkeypatch.setattr(sp, "_DENSE_MAX_CELLS", 0)
    monkeypatch.setattr(sp, "_DENSE_CELLS_PER_VOXEL", 0)
    x = SparseTensor(feats, coords)
    b = net(x)
    assert not x.manager.lookup(16).dense
    torch.testing.assert_close(a, b)


def test_batch_norm_on_a_single_site_says_what_to_do():
    from logosp.models import SparseBatchNorm

    x = SparseTensor(torch.ones(1, 2), torch.zeros(1, 4, dtype=torch.int64))
    with pytest.raises(InputError, match="at least 2 active sites"):
        SparseBatchNorm(2).train()(x)
    assert SparseBatchNorm(2).eval()(x).feats.shape == (1, 2)


def test_negative_coordinates_and_batches_are_separate():
    coords = torch.tensor([[0, -3, -3, -3], [0, -2, -3, -3], [1, -2, -3, -3]])
    x = SparseTensor(torch.ones(3, 1), coords)
    conv = SparseConv3d(1, 1, 3)
    with torch.no_grad():
        conv.weight.fill_(1.0)
    out = conv(x).feats[:, 0]
    # Each site of scene 0 sees two active voxels; scene 1's lone site sees only itself.
    assert out.tolist() == [2.0, 2.0, 1.0]


def test_kernel_maps_are_cached_per_stride():
    coords, _ = _random_sites(seed=5)
    x = SparseTensor(torch.randn(len(coords), 2), coords)
    SparseConv3d(2, 2, 3)(x)
    km = x.manager.kernel_map(1, 1, 3, 1)
    SparseConv3d(2, 2, 3)(x)
    assert x.manager.kernel_map(1, 1, 3, 1) is km


def test_deterministic_across_runs():
    coords, _ = _random_sites(seed=6)
    outs = []
    for _ in range(2):
        torch.manual_seed(0)
        conv = SparseConv3d(2, 3, 3)
        f = torch.randn(len(coords), 2, requires_grad=True)
        y = conv(SparseTensor(f, coords)).feats
        y.square().sum().backward()
        outs.append((y.detach(), f.grad, conv.weight.grad))
    for a, b in zip(*outs):
        assert torch.equal(a, b)


def test_validation_messages():
    with pytest.raises(InputError, match="coords: expected shape"):
        SparseTensor(torch.ones(2, 1), torch.zeros(2, 3, dtype=torch.int64))
    with pytest.raises(InputError, match="integer dtype"):
        SparseTensor(torch.ones(2, 1), torch.zeros(2, 4))
    with pytest.raises(InputError, match="unique"):
        SparseTensor(torch.ones(2, 1), torch.zeros(2, 4, dtype=torch.int64))
    with pytest.raises(InputError, match="feats: expected 1 rows"):
        SparseTensor(torch.ones(2, 1), torch.zeros(1, 4, dtype=torch.int64))
    with pytest.raises(InputError, match=r"\|c\| < 32768"):
        SparseTensor(torch.ones(1, 1), torch.tensor([[0, 40000, 0, 0]]))
    with pytest.raises(InputError, match="transposed"):
        SparseConv3d(1, 1, 3, transposed=True)
    with pytest.raises(InputError, match="algorithm"):
        SparseConv3d(1, 1, 3, algorithm="magic")
    x = SparseTensor(torch.ones(1, 2), torch.zeros(1, 4, dtype=torch.int64))
    with pytest.raises(InputError, match="expected 3 channels"):
        SparseConv3d(3, 1, 3)(x)


@pytest.mark.parametrize("in_stride,out_stride,kernel_size,dilation",
                         [(1, 1, 5, 1), (1, 1, 3, 2), (2, 2, 3, 1), (1, 2, 2, 1), (2, 4, 2, 1), (1, 1, 1, 1)])
def test_tap_by_tap_kernel_maps_equal_the_table_path(in_stride, out_stride, kernel_size, dilation):
    # The tap-by-tap build (mirrored taps of submanifold maps swapped, the identity tap not
    # looked up) gives the pairs, their order and the identity tap of the (n_out, K) table.
    from logosp.models.sparse import _KernelMap

    coords, _ = _random_sites(seed=11, side=16, density=0.2)
    m = SparseTensor(torch.zeros(len(coords), 1), coords).manager
    km = m.kernel_map(in_stride, out_stride, kernel_size, dilation)
    offsets = kernel_offsets(kernel_size, dilation) * in_stride
    assert m.lookup(in_stride).fast_flat(m.coords(out_stride), offsets) is not None  # the tap path ran
    ref = _KernelMap.from_table(m.lookup(in_stride).find_offsets(m.coords(out_stride), offsets), km.n_in, km.n_out)
    assert torch.equal(km.pair_in, ref.pair_in) and torch.equal(km.pair_out, ref.pair_out)
    assert km.pair_splits == ref.pair_splits and km.identity_tap == ref.identity_tap
    assert (km.identity_tap >= 0) == (in_stride == out_stride)


def _outputs_and_grads(conv, base, manager, stride, wave):
    """``conv``'s output on ``base`` and the gradients of ``sum(out * wave(0, 1, 2, ...))``
    (input, weight): a loss whose every element weighs differently."""
    f = base.clone().requires_grad_(True)
    conv.zero_grad(set_to_none=True)
    out = conv(SparseTensor(f, stride=stride, manager=manager)).feats
    (out * wave(torch.arange(out.numel(), dtype=out.dtype).reshape(out.shape))).sum().backward()
    return out.detach(), f.grad, conv.weight.grad.clone()


@pytest.mark.parametrize("transposed", [False, True])
def test_batched_taps_in_small_runs_give_the_same_values_and_gradients(monkeypatch, transposed):
    # Gathering all taps at once or in runs of a few rows (_BATCH_ELEMENTS) adds the same
    # products (each run's sum is added to the output as a whole: equal to float rounding).
    import logosp.models.conv as conv_mod

    coords, _ = _random_sites(seed=12, side=12, density=0.3)
    g = torch.Generator().manual_seed(0)
    m = SparseTensor(torch.zeros(len(coords), 1), coords).manager
    if transposed:
        conv = SparseConv3d(5, 3, 2, stride=2, transposed=True)
        base = torch.randn(m.coords(2).shape[0], 5, generator=g)
        stride = 2
    else:
        conv = SparseConv3d(5, 3, 3)
        base = torch.randn(len(coords), 5, generator=g)
        stride = 1

    def run():
        return _outputs_and_grads(conv, base, m, stride, torch.sin)

    whole = run()
    monkeypatch.setattr(conv_mod, "_BATCH_ELEMENTS", 40)  # a few rows per run
    assert len(conv_mod._tap_groups(m.kernel_map(1, stride, conv.kernel_size, 1).batched[2], 5)) > 3
    pieces = run()
    for a, b in zip(whole, pieces):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert all(torch.equal(a, b) for a, b in zip(pieces, run()))  # and the same every time


@pytest.mark.parametrize("kind", ["submanifold", "strided", "transposed", "gather"])
def test_kept_forward_rows_give_the_same_gradients_as_gathering_again(monkeypatch, kind):
    # A training step's forward keeps its gathered rows for the weight gradient
    # (conv._SAVED_ELEMENTS), and a submanifold map's backward gathers grad_out once for both
    # gradients (conv._mirrored_backward): the same products in the same order as gathering
    # each again, so the same bits, also in runs of a few rows (_BATCH_ELEMENTS,
    # _GATHER_ELEMENTS); a frozen layer keeps nothing. "gather": a 3-channel layer, the
    # stem's im2col algorithm.
    import logosp.models.conv as conv_mod

    coords, _ = _random_sites(seed=14, side=12, density=0.3)
    g = torch.Generator().manual_seed(2)
    m = SparseTensor(torch.zeros(len(coords), 1), coords).manager
    c_in = 3 if kind == "gather" else 5
    conv, stride = {"submanifold": (SparseConv3d(5, 6, 3), 1),
                    "strided": (SparseConv3d(5, 6, 2, stride=2), 1),
                    "transposed": (SparseConv3d(5, 6, 2, stride=2, transposed=True), 2),
                    "gather": (SparseConv3d(3, 6, 3), 1)}[kind]
    base = torch.randn(m.coords(stride).shape[0], c_in, generator=g)
    km = m.kernel_map(1, 1, 3, 1) if kind in ("submanifold", "gather") else m.kernel_map(1, 2, 2, 1)
    assert km.mirrored == (kind in ("submanifold", "gather"))
    slot, shape = ((2, (km.n_out, 27 * 3)) if kind == "gather"
                   else (4, (km.batched[0].numel(), c_in)))

    def run():
        f = base.clone().requires_grad_(True)
        out = conv(SparseTensor(f, stride=stride, manager=m)).feats
        kept = out.grad_fn.saved_tensors[slot]
        (out * torch.sin(torch.arange(out.numel(), dtype=out.dtype).reshape(out.shape))).sum().backward()
        grads = (out.detach(), f.grad, conv.weight.grad.clone())
        conv.zero_grad(set_to_none=True)
        return grads, kept

    kept_run, kept = run()
    assert kept is not None and kept.shape == shape
    conv.weight.requires_grad_(False)  # a frozen layer needs no weight gradient: keeps nothing
    f = base.clone().requires_grad_(True)
    assert conv(SparseTensor(f, stride=stride, manager=m)).feats.grad_fn.saved_tensors[slot] is None
    conv.weight.requires_grad_(True)
    monkeypatch.setattr(conv_mod, "_SAVED_ELEMENTS", 0)
    gathered, none = run()
    assert none is None
    for a, b in zip(kept_run, gathered):
        assert torch.equal(a, b)
    monkeypatch.setattr(conv_mod, "_BATCH_ELEMENTS", 40)
    monkeypatch.setattr(conv_mod, "_GATHER_ELEMENTS", 200)
    pieces, _ = run()
    monkeypatch.setattr(conv_mod, "_SAVED_ELEMENTS", 1 << 24)
    kept_pieces, _ = run()
    for a, b in zip(pieces, kept_pieces):
        assert torch.equal(a, b)
    for a, b in zip(kept_run, pieces):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("transposed", [False, True])
def test_cpu_scatter_equals_index_add_on_any_thread_count(transposed):
    # On CPU the pairs are summed by a 0/1 CSR product (conv._scatter): each output row is one
    # ordered sum, so 1 and 2 threads give the same bits, the values equal a serial
    # index_add_ to float rounding, and torch's deterministic flag is left as it was.
    coords, _ = _random_sites(seed=13, side=14, density=0.4)
    g = torch.Generator().manual_seed(1)
    m = SparseTensor(torch.zeros(len(coords), 1), coords).manager
    torch.manual_seed(5)  # the weights too: the same layer every run
    conv = (SparseConv3d(6, 4, 2, stride=2, transposed=True) if transposed
            else SparseConv3d(6, 4, 3))
    n = m.coords(2).shape[0] if transposed else len(coords)
    base = torch.randn(n, 6, generator=g) * torch.logspace(-3, 3, n)[:, None]

    def run():
        return _outputs_and_grads(conv, base, m, 2 if transposed else 1, torch.cos)

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = run()
        torch.set_num_threads(2)
        two = run()
    finally:
        torch.set_num_threads(before)
    assert not torch.are_deterministic_algorithms_enabled()
    for a, b in zip(one, two):
        assert torch.equal(a, b)
    # The same layer, its pairs added by a serial index_add_ in float64.
    km = m.kernel_map(1, 2, 2, 1) if transposed else m.kernel_map(1, 1, 3, 1)
    pi, po, taps = km.batched
    src, dst = (po, pi) if transposed else (pi, po)
    x = base.double()
    w = conv.weight.detach().double()
    ref = (x @ w[km.identity_tap] if km.identity_tap >= 0
           else x.new_zeros(km.n_in if transposed else km.n_out, 4))
    # and the sums of the terms' magnitudes: float32 rounding is relative to those (the rows'
    # scales span 1e-3..1e3, so an output can be small beside the terms that cancel in it)
    size = (x.abs() @ w[km.identity_tap].abs() if km.identity_tap >= 0
            else torch.zeros_like(ref))
    for k, s_, e in taps:
        ref.index_add_(0, dst[s_:e], x.index_select(0, src[s_:e]) @ w[k])
        size.index_add_(0, dst[s_:e], x.index_select(0, src[s_:e]).abs() @ w[k].abs())
    err = (one[0].double() - ref).abs()
    assert bool((err <= 1e-6 * size + 1e-12).all()), float((err / (size + 1e-30)).max())
    assert any(key[0] == "sum" for key in km.derived)  # the CSR path ran


@pytest.mark.parametrize("kernel_size,in_stride,out_stride", [(5, 1, 1), (3, 2, 2), (2, 1, 2)])
def test_table_rows_from_the_lookup_equal_the_tables_of_the_pairs(kernel_size, in_stride, out_stride):
    # rows()/reverse_rows() read blocks of out_in/in_out straight from the dense lookup (the
    # gather algorithm's source, no pair lists); they must equal the tables built from the
    # pairs, block by block, with n_in / n_out where a neighbour is absent.
    coords, _ = _random_sites(seed=21, side=14, density=0.35)
    km = SparseTensor(torch.zeros(len(coords), 1), coords).manager.kernel_map(
        in_stride, out_stride, kernel_size, 1)
    assert km._source is not None and km._pairs is None  # nothing built yet
    rows = torch.cat([km.rows(a, min(km.n_out, a + 37)) for a in range(0, km.n_out, 37)])
    back = torch.cat([km.reverse_rows(a, min(km.n_in, a + 37)) for a in range(0, km.n_in, 37)])
    assert torch.equal(rows.long(), km.out_in) and torch.equal(back.long(), km.in_out)
    assert int((rows == km.n_in).sum()) == km.n_out * kernel_size ** 3 - km.n_pairs


@pytest.mark.parametrize("transposed", [False, True])
def test_gather_in_small_blocks_equals_the_pairs(monkeypatch, transposed):
    # The gather algorithm a few rows at a time (_GATHER_ELEMENTS): the same outputs and both
    # gradients as the pairs, and the same bits every time.
    import logosp.models.conv as conv_mod

    coords, _ = _random_sites(seed=22, side=12, density=0.3)
    g = torch.Generator().manual_seed(3)
    m = SparseTensor(torch.zeros(len(coords), 1), coords).manager
    if transposed:
        conv, stride = SparseConv3d(3, 5, 2, stride=2, transposed=True), 2
    else:
        conv, stride = SparseConv3d(3, 5, 5), 1
    base = torch.randn(m.coords(stride).shape[0], 3, generator=g)

    def run(algorithm):
        conv.algorithm = algorithm
        return _outputs_and_grads(conv, base, m, stride, torch.sin)

    pairs = run("pairs")
    monkeypatch.setattr(conv_mod, "_GATHER_ELEMENTS", 200)  # blocks of a few rows
    gathered = run("gather")
    for a, b in zip(pairs, gathered):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert all(torch.equal(a, b) for a, b in zip(gathered, run("gather")))


def test_auto_runs_the_stem_by_gather_without_pair_lists():
    # "auto" (the default): a 3-channel layer on CPU is gathered from the lookup, so its
    # kernel map never builds pair lists; a 16-channel layer runs the pairs.
    from logosp.models.conv import resolve_algorithm

    assert resolve_algorithm("auto", 3, 5, False, "cpu") == "gather"
    assert resolve_algorithm("auto", 16, 3, False, "cpu") == "pairs"
    assert resolve_algorithm("auto", 3, 5, False, "cuda") == "pairs"
    assert resolve_algorithm("auto", 3, 2, True, "cpu") == "pairs"
    assert resolve_algorithm("pairs", 3, 5, False, "cpu") == "pairs"
    coords, _ = _random_sites(seed=23, side=12, density=0.3)
    x = SparseTensor(torch.randn(len(coords), 3, requires_grad=True), coords)
    stem = SparseConv3d(3, 16, 5)
    assert stem.algorithm == "auto"
    SparseConv3d(16, 4, 3)(stem(x)).feats.sum().backward()
    assert x.manager.kernel_map(1, 1, 5, 1)._pairs is None
    assert x.manager.kernel_map(1, 1, 3, 1)._pairs is not None
    assert x.feats.grad is not None and stem.weight.grad.abs().sum() > 0
