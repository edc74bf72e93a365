"""The sparse-convolution backends (logosp.models.backend): choice, refusals, equal outputs.

spconv's CPU wheel runs the forward pass only, so the equality tests compare forwards under
``torch.no_grad()``; the GPU training path is checked here up to the device (the pairs and
weight view it hands spconv, the refusal of CPU training).
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import require_module, require_shared

from logosp.config import apply_overrides, get_preset
from logosp.exceptions import ConfigError, InputError
from logosp.models import Res16FPN18, SparseConv3d, SparseTensor, resolve_backend, set_backend, voxelize
from logosp.models.backend import _indice_pairs
from logosp.training.phase import phase_settings
from logosp.training.spec import TrainSpec, check_backend, training_hash

SPCONV_FIX = "pip install -e '.[test]' (or '.[spconv]'): spconv's CPU wheel, Linux x86_64"


def _no_spconv(monkeypatch):
    # A None entry in sys.modules makes ``import spconv.pytorch`` raise ImportError.
    monkeypatch.setitem(sys.modules, "spconv", None)
    monkeypatch.setitem(sys.modules, "spconv.pytorch", None)


def test_auto_and_torch_resolve_to_torch_off_cuda(monkeypatch):
    assert resolve_backend("torch", "cpu") == "torch"
    assert resolve_backend("auto", "cpu") == "torch"
    _no_spconv(monkeypatch)
    assert resolve_backend("auto", "cuda") == "torch"  # auto never fails: torch runs anywhere


def test_spconv_without_spconv_names_the_extra(monkeypatch):
    _no_spconv(monkeypatch)
    with pytest.raises(ConfigError, match=r"models.backend=spconv: spconv does not import .*logosp\[spconv\]"):
        resolve_backend("spconv", "cuda")


def test_spconv_training_on_cpu_is_refused_naming_the_device():
    require_module("spconv.pytorch", SPCONV_FIX)
    with pytest.raises(ConfigError, match="training on cpu is refused: spconv's CPU build has no backward"):
        resolve_backend("spconv", "cpu")
    assert resolve_backend("spconv", "cpu", training=False) == "spconv"
    cfg = apply_overrides(get_preset("demo-paper"), ["models.backend=spconv"])
    with pytest.raises(ConfigError, match="training on cpu is refused"):
        check_backend(cfg, "cpu")


def test_bad_backend_names():
    with pytest.raises(ConfigError, match="models.backend must be 'torch', 'spconv' or 'auto'"):
        apply_overrides(get_preset("demo-paper"), ["models.backend=cudnn"])
    with pytest.raises(ConfigError, match="models.backend: expected one of"):
        resolve_backend("mink", "cpu")
    with pytest.raises(InputError, match="backend: expected one of"):
        SparseConv3d(4, 4, 3, backend="auto")
    with pytest.raises(InputError, match="resolve 'auto' with resolve_backend"):
        set_backend(Res16FPN18(), "auto")


def test_backend_is_a_phase_setting_outside_the_training_hash(tmp_path):
    # A run (and its checkpoint) moves between backends: the hash leaves the section out.
    base = get_preset("demo-paper")
    other = apply_overrides(base, ["models.backend=torch"])
    assert phase_settings(base, "distill")["backend"] == "auto"
    assert phase_settings(other, "distill")["backend"] == "torch"
    spec = TrainSpec(cfg=base, store=str(tmp_path), names=("a",), run_dir=str(tmp_path))
    assert training_hash(spec) == training_hash(TrainSpec(cfg=other, store=str(tmp_path), names=("a",),
                                                          run_dir=str(tmp_path)))


def test_cli_refuses_spconv_before_any_work(tmp_path):
    # Without CUDA (hidden from the job, so that this holds on a GPU machine too) or without
    # spconv the job stops at its plan: one line, exit 2, nothing written.
    out = tmp_path / "demo"
    res = subprocess.run([sys.executable, "-m", "logosp", "run", "demo", "--out", str(out), "--scenes", "2",
                          "--set", "models.backend=spconv"], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "CUDA_VISIBLE_DEVICES": ""})
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "models.backend=spconv" in lines[0], res.stderr[-2000:]
    assert ("training on cpu is refused" in lines[0]) or ("logosp[spconv]" in lines[0])
    assert not (out / "store").exists()


def _scene_tensor(step: int = 4) -> SparseTensor:
    vert = np.load(require_shared("scannet", "scene0000_00", "vert.npy"))[::step]
    vox = voxelize(vert[:, :3] - vert[:, :3].mean(0), 0.05)
    rgb = torch.from_numpy(vert[:, 3:6].astype(np.float32) / 255.0 - 0.5)
    return vox.sparse_tensor(vox.mean(rgb))


@pytest.mark.parametrize("kernel_size,stride,transposed", [(3, 1, False), (5, 1, False), (2, 2, False),
                                                           (2, 2, True)])
def test_spconv_layer_forward_equals_torch(kernel_size, stride, transposed):
    require_module("spconv.pytorch", SPCONV_FIX)
    x = _scene_tensor()
    torch.manual_seed(0)
    if transposed:
        coarse = SparseTensor(torch.randn(x.manager.coords(2).shape[0], 8), stride=2, manager=x.manager)
        conv, inp = SparseConv3d(8, 16, 2, stride=2, transposed=True), coarse
    else:
        conv = SparseConv3d(8, 16, kernel_size, stride=stride)
        inp = SparseTensor(torch.randn(x.feats.shape[0], 8), stride=1, manager=x.manager)
    with torch.no_grad():
        ref = conv(inp).feats
        conv.backend = "spconv"
        got = conv(inp).feats
    assert got.shape == ref.shape
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-4)


def test_spconv_network_forward_equals_torch_and_checkpoints_move():
    require_module("spconv.pytorch", SPCONV_FIX)
    x = _scene_tensor()
    torch.manual_seed(1)
    net = Res16FPN18(planes=(16, 32, 64, 128)).eval()
    with torch.no_grad():
        ref = net(x)
    # A torch-backend state dict loads into a network switched to spconv: one weight layout.
    other = set_backend(Res16FPN18(planes=(16, 32, 64, 128)), "spconv").eval()
    other.load_state_dict(net.state_dict())
    assert {k: v.shape for k, v in other.state_dict().items()} == {k: v.shape for k, v in net.state_dict().items()}
    with torch.no_grad():
        got = other(x)
    torch.testing.assert_close(got, ref, rtol=0, atol=1e-4)
    assert float((got - ref).abs().max()) < 1e-4 < float(ref.abs().max())


def test_spconv_training_on_cpu_is_refused_at_the_layer():
    require_module("spconv.pytorch", SPCONV_FIX)
    x = _scene_tensor(8)
    conv = SparseConv3d(3, 8, 3, backend="spconv")
    with pytest.raises(InputError, match="spconv's CPU build has no backward pass"):
        conv(x)


def test_indice_pairs_hand_spconv_the_kernel_map():
    # What the GPU path hands spconv, checked without spconv: per tap the first num[k]
    # entries are the map's (input, output) pairs, the rest -1.
    x = _scene_tensor(8)
    km = x.manager.kernel_map(1, 1, 3, 1)
    pairs, num = _indice_pairs(km)
    assert pairs.dtype == torch.int32 and num.dtype == torch.int32
    assert pairs.shape == (2, 27, max(km.pair_splits)) and num.tolist() == km.pair_splits
    start = 0
    for k, n in enumerate(km.pair_splits):
        assert torch.equal(pairs[0, k, :n].long(), km.pair_in[start:start + n])
        assert torch.equal(pairs[1, k, :n].long(), km.pair_out[start:start + n])
        assert bool((pairs[:, k, n:] == -1).all())
        start += n
    # spconv's submanifold path reads the centre tap as the identity and mirrored taps as
    # equally long: true of logosp's maps.
    assert km.identity_tap == 13 and km.pair_splits == km.pair_splits[::-1]
    assert _indice_pairs(km) is _indice_pairs(km)  # built once per map
