"""DINOv2 backbone: equivalence with transformers' Dinov2Model, the official key layout,
position-embedding resampling, pre-processing and loader errors."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from conftest import require_module
import torch
import torch.nn.functional as F

from logosp.exceptions import CorruptFileError, InputError
from logosp.features.dinov2 import (
    ARCHS,
    DINOv2ViT,
    ViTConfig,
    WeightsNotFoundError,
    hub_checkpoint_path,
    load_dinov2,
    official_state_dict,
    preprocess,
)

transformers = require_module("transformers")

# Two sizes off the 4x4 training grid (56 px): both need interpolation, one is non-square.
SIZES = [(42, 70), (84, 28)]


def _hf_model(tmp_path, *, registers: int = 0, swiglu: bool = False, seed: int = 0):
    torch.manual_seed(seed)
    kw = {"hidden_size": 48, "num_hidden_layers": 2, "num_attention_heads": 3,
          "image_size": 56, "patch_size": 14, "use_swiglu_ffn": swiglu}
    if registers:
        cfg = transformers.Dinov2WithRegistersConfig(num_register_tokens=registers, **kw)
        model = transformers.Dinov2WithRegistersModel(cfg)
    else:
        model = transformers.Dinov2Model(transformers.Dinov2Config(**kw))
    # The HF init sets LayerScale to 1 and biases to 0; randomise everything so that no
    # parameter can be silently dropped or mis-mapped without changing the output.
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    model.eval()
    out = tmp_path / ("hf_reg" if registers else "hf")
    model.save_pretrained(out)
    return model, out


def _hf_patch_tokens(model, x, registers=0):
    with torch.no_grad():
        hidden = model(pixel_values=x).last_hidden_state
    return hidden[:, 1 + registers:]


def _ours_tokens(model, x):
    with torch.no_grad():
        return model(x).flatten(2).transpose(1, 2)


@pytest.mark.parametrize("registers,swiglu", [(0, False), (0, True), (4, False)])
def test_matches_transformers(tmp_path, registers, swiglu):
    hf, folder = _hf_model(tmp_path, registers=registers, swiglu=swiglu)
    ours = load_dinov2(folder, arch=None)
    assert ours.source["format"] == "huggingface"
    assert ours.config.num_register_tokens == registers
    for h, w in SIZES:
        x = torch.randn(2, 3, h, w, generator=torch.Generator().manual_seed(h))
        ref = _hf_patch_tokens(hf, x, registers)
        got = _ours_tokens(ours, x)
        assert got.shape == ref.shape == (2, (h // 14) * (w // 14), 48)
        assert (got - ref).abs().max().item() < 1e-4


def test_output_layout_is_row_major_patch_grid(tmp_path):
    hf, folder = _hf_model(tmp_path)
    ours = load_dinov2(folder, arch=None)
    x = torch.randn(1, 3, 42, 70)
    fmap = ours(x)
    assert fmap.shape == (1, 48, 3, 5)
    ref = _hf_patch_tokens(hf, x)[0].reshape(3, 5, 48)
    assert torch.allclose(fmap[0].permute(1, 2, 0), ref, atol=1e-4)


def _hf_to_official_names(sd: dict) -> dict:
    """An independent rename of HF keys to facebookresearch/dinov2 names (test oracle)."""
    out = {"cls_token": sd["embeddings.cls_token"], "mask_token": sd["embeddings.mask_token"],
           "pos_embed": sd["embeddings.position_embeddings"],
           "patch_embed.proj.weight": sd["embeddings.patch_embeddings.projection.weight"],
           "patch_embed.proj.bias": sd["embeddings.patch_embeddings.projection.bias"],
           "norm.weight": sd["layernorm.weight"], "norm.bias": sd["layernorm.bias"]}
    n = 1 + max(int(k.split(".")[2]) for k in sd if k.startswith("encoder.layer."))
    for i in range(n):
        p, q = f"encoder.layer.{i}.", f"blocks.{i}."
        for t in ("weight", "bias"):
            out[q + f"attn.qkv.{t}"] = torch.cat(
                [sd[p + f"attention.attention.{s}.{t}"] for s in ("query", "key", "value")])
            out[q + f"attn.proj.{t}"] = sd[p + f"attention.output.dense.{t}"]
            for j in (1, 2):
                out[q + f"norm{j}.{t}"] = sd[p + f"norm{j}.{t}"]
                out[q + f"mlp.fc{j}.{t}"] = sd[p + f"mlp.fc{j}.{t}"]
        out[q + "ls1.gamma"] = sd[p + "layer_scale1.lambda1"]
        out[q + "ls2.gamma"] = sd[p + "layer_scale2.lambda1"]
    return out


def _tiny_cfg(**kw):
    base = {"embed_dim": 48, "depth": 2, "num_heads": 3, "img_size": 56, "name": "tiny"}
    base.update(kw)
    return ViTConfig(**base)


def test_official_layout_matches_transformers(tmp_path):
    from safetensors.torch import load_file

    hf, folder = _hf_model(tmp_path)
    # The file on disk, in the published facebook/dinov2-small key layout.
    sd = _hf_to_official_names(load_file(folder / "model.safetensors"))
    path = tmp_path / "dinov2_tiny_pretrain.pth"
    torch.save(sd, path)
    # HF's resampling ("size") so that the official-layout weights must give HF's output.
    ours = load_dinov2(path, arch=_tiny_cfg(interpolation="size"))
    assert ours.source["format"] == "official"
    for h, w in SIZES:
        x = torch.randn(1, 3, h, w)
        assert (_ours_tokens(ours, x) - _hf_patch_tokens(hf, x)).abs().max().item() < 1e-4


def test_official_state_dict_round_trip_and_wrappers(tmp_path):
    torch.manual_seed(1)
    net = DINOv2ViT(_tiny_cfg(num_register_tokens=4))
    sd = official_state_dict(net)
    assert "register_tokens" in sd and "blocks.1.ls2.gamma" in sd and "mask_token" in sd
    x = torch.randn(1, 3, 42, 70)
    ref = _ours_tokens(net.eval(), x)
    # Flat file, training-style wrapper with a "backbone." prefix, and chunked blocks.
    chunked = {re.sub(r"^blocks\.(\d+)\.", r"blocks.0.\1.", k): v for k, v in sd.items()}
    variants = {"flat.pth": sd,
                "wrapped.pth": {"teacher": {f"backbone.{k}": v for k, v in sd.items()}},
                "chunked.pth": chunked}
    for name, obj in variants.items():
        torch.save(obj, tmp_path / name)
        got = load_dinov2(tmp_path / name, arch=_tiny_cfg(num_register_tokens=4))
        assert torch.equal(_ours_tokens(got, x), ref), name


def _official_resample(pos_embed, h, w, offset, antialias):
    """facebookresearch/dinov2's interpolate_pos_encoding, restated (test oracle)."""
    n = pos_embed.shape[1] - 1
    m = int(math.sqrt(n))
    grid = pos_embed[:, 1:].float().reshape(1, m, m, -1).permute(0, 3, 1, 2)
    kw = ({"scale_factor": (float(h + offset) / m, float(w + offset) / m)} if offset
          else {"size": (h, w)})
    out = F.interpolate(grid, mode="bicubic", antialias=antialias, **kw)
    return torch.cat([pos_embed[:, :1], out.permute(0, 2, 3, 1).reshape(1, h * w, -1)], 1)


@pytest.mark.parametrize("interp,offset,antialias", [("offset", 0.1, False),
                                                     ("antialias", 0.0, True),
                                                     ("size", 0.0, False)])
def test_pos_embed_resampling_matches_official_code(interp, offset, antialias):
    torch.manual_seed(2)
    net = DINOv2ViT(ViTConfig(embed_dim=16, depth=1, num_heads=2, interpolation=interp))
    for h, w in [(68, 91), (32, 57), (77, 77), (20, 30)]:
        got = net.interpolate_pos_encoding(h, w)
        ref = _official_resample(net.pos_embed.detach(), h, w, offset, antialias)
        assert got.shape == (1, 1 + h * w, 16)
        assert torch.allclose(got, ref, atol=1e-6)
    assert net.interpolate_pos_encoding(37, 37) is net.pos_embed


def test_resampling_modes_differ():
    # The three conventions are really different; a loader that picked the wrong one for
    # a checkpoint would change the features.
    torch.manual_seed(3)
    nets = {m: DINOv2ViT(ViTConfig(embed_dim=16, depth=1, num_heads=2, interpolation=m))
            for m in ("offset", "antialias", "size")}
    sd = nets["offset"].state_dict()
    for n in nets.values():
        n.load_state_dict(sd)
    pe = {m: n.interpolate_pos_encoding(68, 91) for m, n in nets.items()}
    assert (pe["offset"] - pe["size"]).abs().max() > 1e-3
    assert (pe["antialias"] - pe["size"]).abs().max() > 1e-3


def test_archs_have_released_shapes():
    assert ARCHS["vits14"].embed_dim == 384 and ARCHS["vits14"].depth == 12
    assert ARCHS["vitg14"].ffn == "swiglu" and ARCHS["vitg14"].ffn_hidden == 4096
    assert ARCHS["vitb14_reg4"].num_register_tokens == 4
    assert ARCHS["vitl14_reg4"].interpolation == "antialias"
    net = DINOv2ViT("vits14")
    n_params = sum(p.numel() for p in net.parameters())
    assert 21.5e6 < n_params < 22.5e6  # ViT-S/14: 22.06M with pos-embed and mask token
    assert net.pos_embed.shape == (1, 1370, 384)


def test_renamed_key_is_named(tmp_path):
    net = DINOv2ViT(_tiny_cfg())
    sd = official_state_dict(net)
    sd["blocks.1.attn.qkv_renamed.weight"] = sd.pop("blocks.1.attn.qkv.weight")
    torch.save(sd, tmp_path / "bad.pth")
    with pytest.raises(CorruptFileError,
                       match=r"missing keys: blocks\.1\.attn\.qkv\.weight.*unexpected keys: "
                             r"blocks\.1\.attn\.qkv_renamed\.weight"):
        load_dinov2(tmp_path / "bad.pth", arch=_tiny_cfg())


def test_renamed_hf_key_is_named(tmp_path):
    from safetensors.torch import load_file, save_file

    _, folder = _hf_model(tmp_path)
    sd = load_file(folder / "model.safetensors")
    sd["encoder.layer.0.mlp.fc9.weight"] = sd.pop("encoder.layer.0.mlp.fc1.weight")
    save_file(sd, folder / "model.safetensors")
    with pytest.raises(CorruptFileError, match=r"blocks\.0\.mlp\.fc1\.weight.*"
                                               r"encoder\.layer\.0\.mlp\.fc9\.weight"):
        load_dinov2(folder, arch=None)


def test_shape_mismatch_is_named(tmp_path):
    sd = official_state_dict(DINOv2ViT(_tiny_cfg()))
    sd["pos_embed"] = torch.zeros(1, 26, 48)
    torch.save(sd, tmp_path / "p.pth")
    with pytest.raises(CorruptFileError, match=r"shape mismatch: pos_embed: checkpoint "
                                               r"\(1, 26, 48\) vs model \(1, 17, 48\)"):
        load_dinov2(tmp_path / "p.pth", arch=_tiny_cfg())


def test_wrong_architecture(tmp_path):
    _, folder = _hf_model(tmp_path)
    with pytest.raises(CorruptFileError, match=r"wrong architecture.*embed_dim=48.*"
                                               r"arch='vits14'"):
        load_dinov2(folder, arch="vits14")
    # An official ViT-S file loaded as ViT-B: named as a vits14 checkpoint.
    torch.save(official_state_dict(DINOv2ViT("vits14")), tmp_path / "s.pth")
    with pytest.raises(CorruptFileError, match=r"is a vits14.*arch='vitb14'"):
        load_dinov2(tmp_path / "s.pth", arch="vitb14")
    assert load_dinov2(tmp_path / "s.pth", arch=None).config.name == "vits14"


def test_missing_files_say_where(tmp_path, monkeypatch):
    with pytest.raises(WeightsNotFoundError, match=r"nope\.pth: no such file.*nothing is "
                                                   r"downloaded.*dinov2_vits14_pretrain\.pth"):
        load_dinov2(tmp_path / "nope.pth")
    with pytest.raises(WeightsNotFoundError, match=r"no DINOv2 weights in this folder"):
        load_dinov2(tmp_path)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    expected = tmp_path / "th" / "hub" / "checkpoints" / "dinov2_vits14_pretrain.pth"
    assert hub_checkpoint_path("vits14") == expected
    with pytest.raises(WeightsNotFoundError, match=re.escape(str(expected))):
        load_dinov2(None)
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(CorruptFileError, match=r"junk\.pth: cannot read checkpoint"):
        load_dinov2(tmp_path / "junk.pth")


def test_hub_cache_lookup(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    cfg = ARCHS["vits14"]
    net = DINOv2ViT(cfg)
    path = hub_checkpoint_path("vits14")
    path.parent.mkdir(parents=True)
    torch.save(official_state_dict(net), path)
    got = load_dinov2()
    assert got.source["path"] == str(path) and len(got.source["sha256"]) == 64
    assert got.config.interpolation == "offset"  # what torch.hub's dinov2_vits14 does
    x = torch.randn(1, 3, 28, 42)
    assert torch.equal(_ours_tokens(got, x), _ours_tokens(net.eval(), x))


def test_forward_input_checks():
    net = DINOv2ViT(_tiny_cfg()).eval()
    with pytest.raises(InputError, match="multiples of 14"):
        net(torch.zeros(1, 3, 30, 42))
    with pytest.raises(InputError, match=r"\(B, 3, H, W\)"):
        net(torch.zeros(1, 30, 42, 3))
    with pytest.raises(InputError, match="float"):
        net(torch.zeros(1, 3, 28, 28, dtype=torch.uint8))


def test_preprocess():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (2, 30, 40, 3), dtype=np.uint8)
    x = preprocess(img, size=(28, 42))
    assert x.shape == (2, 3, 28, 42) and x.dtype == torch.float32
    same = preprocess(img[0], size=(28, 42))  # a single (H, W, 3) image
    assert same.shape == (1, 3, 28, 42)
    # At its own size the image is only normalised: exact ImageNet statistics.
    flat = np.full((1, 28, 28, 3), 255, np.uint8)
    y = preprocess(flat, size=(28, 28))
    expect = (1 - torch.tensor([0.485, 0.456, 0.406])) / torch.tensor([0.229, 0.224, 0.225])
    assert torch.allclose(y[0, :, 5, 5], expect)
    assert preprocess(img).shape == (2, 3, 28, 42)  # rounded to the nearest multiple
    with pytest.raises(InputError, match="multiples of 14"):
        preprocess(img, size=(30, 42))
    with pytest.raises(InputError, match="uint8"):
        preprocess(img.astype(np.float32))
    with pytest.raises(InputError, match=r"\(B, H, W, 3\)"):
        preprocess(img[..., :2])


def test_hf_bin_and_single_file(tmp_path):
    from safetensors.torch import load_file

    hf, folder = _hf_model(tmp_path)
    x = torch.randn(1, 3, 42, 70)
    ref = _hf_patch_tokens(hf, x)
    direct = load_dinov2(folder / "model.safetensors", arch=None)  # config.json beside it
    assert (_ours_tokens(direct, x) - ref).abs().max().item() < 1e-4
    # The older pytorch_model.bin layout (same key names, pickled).
    torch.save(load_file(folder / "model.safetensors"), folder / "pytorch_model.bin")
    (folder / "model.safetensors").unlink()
    from_bin = load_dinov2(folder, arch=None)
    assert from_bin.source["path"].endswith("pytorch_model.bin")
    assert (_ours_tokens(from_bin, x) - ref).abs().max().item() < 1e-4
    (folder / "config.json").unlink()
    with pytest.raises(WeightsNotFoundError, match="no config.json"):
        load_dinov2(folder, arch=None)


def test_encoder_protocol(tmp_path):
    from logosp.features.dinov2 import DINOv2Encoder
    from logosp.features.encoders import PixelEncoder

    _, folder = _hf_model(tmp_path)
    enc = DINOv2Encoder.from_weights(folder, arch=None, input_size=(28, 42))
    assert isinstance(enc, PixelEncoder)
    assert (enc.dim, enc.stride, enc.name) == (48, 14, "dinov2-hf-dinov2")
    assert enc.output_size(968, 1296) == (2, 3)
    img = np.random.default_rng(0).integers(0, 256, (2, 30, 40, 3), dtype=np.uint8)
    out = enc.encode(img)
    assert out.shape == (2, 48, 2, 3) and out.dtype == torch.float32
    # uint8 channels-last and float channels-first in [0, 1] are the same input.
    as_float = torch.from_numpy(img).permute(0, 3, 1, 2).float() / 255
    assert torch.allclose(enc.encode(as_float), out, atol=1e-5)
    # Equal to running the network on preprocess() output.
    with torch.no_grad():
        assert torch.allclose(enc.model(preprocess(img, size=(28, 42))), out, atol=1e-5)
    s = enc.settings()
    assert s["weights_sha256"] == enc.model.source["sha256"] and s["input_size"] == [28, 42]
    free = DINOv2Encoder(DINOv2ViT(_tiny_cfg()))
    assert free.output_size(30, 40) == (2, 3) and free.weights_sha256 == ""
    with pytest.raises(InputError, match="multiples of 14"):
        DINOv2Encoder(DINOv2ViT(_tiny_cfg()), input_size=(30, 42))
    with pytest.raises(InputError, match="expected a DINOv2ViT"):
        DINOv2Encoder(object())


def test_hf_file_without_config_uses_hf_resampling(tmp_path):
    from safetensors.torch import load_file

    hf, folder = _hf_model(tmp_path)
    lone = tmp_path / "lone" / "weights.bin"
    lone.parent.mkdir()
    torch.save(load_file(folder / "model.safetensors"), lone)
    got = load_dinov2(lone, arch=_tiny_cfg())
    assert got.source["format"] == "huggingface" and got.config.interpolation == "size"
    x = torch.randn(1, 3, 42, 70)
    assert (_ours_tokens(got, x) - _hf_patch_tokens(hf, x)).abs().max().item() < 1e-4
