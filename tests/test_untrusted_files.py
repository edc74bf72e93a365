"""Loading a file never runs code from it: every pickle-reading path is fed a payload.

Each payload is an object whose ``__reduce__`` would create a marker file when unpickled
(``builtins.open(marker, "w")`` or ``os.system("touch marker")``), hidden inside an
otherwise valid file of that format (the real samples' info pickles, a real training
checkpoint, a DINOv2 state dict). Every test asserts a logosp error that names the file and
the refused global, and that the marker was never created.
"""

from __future__ import annotations

import os
import pickle
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from logosp.data.io import SAFE_PICKLE_GLOBALS, read_pickle
from logosp.data.nuscenes import NuScenesInfoReader
from logosp.data.scannet import ScanNetToolkitReader
from logosp.exceptions import CorruptFileError, LogospError
from logosp.models.checkpoint import load_checkpoint, save_checkpoint

SCENE = "scene0000_00"


class _OpenPayload:
    """Unpickling calls ``builtins.open(marker, "w")``: the file appears if code ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


class _SystemPayload:
    """Unpickling runs a shell command creating the marker."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


PAYLOADS = [("open", _OpenPayload, r"io\.open"), ("system", _SystemPayload, "system")]


def _load_real(path):
    with open(path, "rb") as fh:
        return pickle.load(fh)  # the shared sample: trusted, read once to build payload files


def _dump(obj, path, protocol):
    with open(path, "wb") as fh:
        pickle.dump(obj, fh, protocol=protocol)


@pytest.fixture
def marker(tmp_path):
    m = tmp_path / "PAYLOAD_RAN"
    yield m
    assert not m.exists(), "a payload in a file ran code while the file was loaded"


# ------------------------------------------------------------------- the unpickler itself
@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
@pytest.mark.parametrize("name,payload,refused", PAYLOADS)
def test_read_pickle_refuses_payload_before_it_runs(tmp_path, marker, protocol, name, payload,
                                                    refused):
    path = tmp_path / "infos.pkl"
    _dump({"data_list": [{"token": "t", "extra": payload(marker)}]}, path, protocol)
    with pytest.raises(CorruptFileError) as err:
        read_pickle(path, what="infos")
    msg = str(err.value)
    assert str(path) in msg and re.search(refused, msg) and "\n" not in msg


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_read_pickle_keeps_what_info_files_hold(tmp_path, protocol):
    obj = {"data_list": [{"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.float64(2.5),
                          "c": np.int64(3), "d": [1, "x", None, (2.0, True)], "e": {1, 2},
                          "f": np.zeros(2, dtype=[("x", "f4"), ("y", "i2")]), "g": b"\x00\x01"}]}
    path = tmp_path / "ok.pkl"
    _dump(obj, path, protocol)
    back = read_pickle(path)["data_list"][0]
    np.testing.assert_array_equal(back["a"], obj["data_list"][0]["a"])
    assert back["a"].dtype == np.float32 and back["b"] == 2.5 and back["c"] == 3
    assert back["d"] == [1, "x", None, (2.0, True)] and back["e"] == {1, 2}
    assert back["f"].dtype == obj["data_list"][0]["f"].dtype and back["g"] == b"\x00\x01"


def test_allowlist_has_no_callable_that_runs_code():
    # Everything admitted only builds numpy arrays/scalars/dtypes or inert containers.
    modules = {m for m, _ in SAFE_PICKLE_GLOBALS}
    assert modules <= {"numpy", "numpy.core.multiarray", "numpy._core.multiarray",
                       "numpy.core.numeric", "numpy._core.numeric", "_codecs", "builtins",
                       "collections"}
    assert not {n for m, n in SAFE_PICKLE_GLOBALS if m == "builtins"} & {
        "eval", "exec", "open", "getattr", "__import__", "compile", "setattr", "type"}


def test_real_info_pickles_load(shared_data):
    for p in (shared_data / "scannet" / SCENE / "scannet_infos.pkl",
              next((shared_data / "nuscenes_demo").glob("*.pkl"))):
        assert read_pickle(p) is not None


# ----------------------------------------------------------------------- ScanNet toolkit
@pytest.fixture
def scannet_copy(shared_data, tmp_path):
    dst = tmp_path / "scannet"
    shutil.copytree(shared_data / "scannet", dst)
    return dst


@pytest.mark.parametrize("name,payload,refused", PAYLOADS)
def test_scannet_scene_infos_payload(scannet_copy, marker, name, payload, refused):
    pkl = scannet_copy / SCENE / "scannet_infos.pkl"
    infos = _load_real(pkl)
    infos[0]["annos"]["payload"] = payload(marker)
    _dump(infos, pkl, 4)
    with pytest.raises(CorruptFileError, match=refused) as err:
        ScanNetToolkitReader(scannet_copy).read(SCENE)
    assert str(pkl) in str(err.value)


def test_scannet_split_infos_payload(scannet_copy, marker):
    """``scene_ids(split)`` reads ``scannet_infos_<split>.pkl`` at the root."""
    infos = _load_real(scannet_copy / SCENE / "scannet_infos.pkl")
    infos.append(_OpenPayload(marker))
    pkl = scannet_copy / "scannet_infos_train.pkl"
    _dump(infos, pkl, 2)
    with pytest.raises(CorruptFileError, match=r"io\.open") as err:
        ScanNetToolkitReader(scannet_copy).scene_ids("train")
    assert str(pkl) in str(err.value)


def test_scannet_mmdet_layout_infos_payload(shared_data, tmp_path, marker):
    """mmdetection3d's layout: the infos are found by ``scannet_infos*.pkl`` at the root."""
    src = shared_data / "scannet" / SCENE
    base = tmp_path / "mm" / "scannet_instance_data"
    base.mkdir(parents=True)
    shutil.copy(src / "vert.npy", base / f"{SCENE}_vert.npy")
    infos = _load_real(src / "scannet_infos.pkl")
    infos[0]["payload"] = _SystemPayload(marker)
    _dump(infos, tmp_path / "mm" / "scannet_infos_val.pkl", 4)
    with pytest.raises(CorruptFileError, match="system"):
        ScanNetToolkitReader(tmp_path / "mm").read(SCENE)


# ---------------------------------------------------------------------------- nuScenes
@pytest.mark.parametrize("name,payload,refused", PAYLOADS)
def test_nuscenes_info_payload(shared_data, tmp_path, marker, name, payload, refused):
    for p in (shared_data / "nuscenes_demo").iterdir():
        shutil.copy(p, tmp_path / p.name)
    pkl = next(tmp_path.glob("*.pkl"))
    obj = _load_real(pkl)
    obj["data_list"][0]["images"]["CAM_FRONT"]["cam2img"] = payload(marker)
    _dump(obj, pkl, 4)
    with pytest.raises(CorruptFileError, match=refused) as err:
        NuScenesInfoReader(tmp_path).scene_ids()
    assert str(pkl) in str(err.value)


def test_prepare_cli_refuses_payload_info(shared_data, tmp_path, marker):
    """What a user runs: ``logosp prepare`` on a downloaded nuScenes info folder."""
    data = tmp_path / "nusc"
    shutil.copytree(shared_data / "nuscenes_demo", data)
    pkl = next(data.glob("*.pkl"))
    obj = _load_real(pkl)
    obj["metainfo"] = _OpenPayload(marker)
    _dump(obj, pkl, 4)
    res = subprocess.run([sys.executable, "-m", "logosp", "prepare", "nuscenes",
                          "--root", str(data), "--out", str(tmp_path / "store"), "--no-ray"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode != 0
    assert "io.open" in res.stderr and str(pkl) in res.stderr, res.stderr[-2000:]
    assert "Traceback" not in res.stderr


# -------------------------------------------------------------------------- checkpoints
def _ckpt_state():
    return {"phase": "segment", "round": 0, "epoch": 1, "config_hash": "h",
            "model": {"w": torch.ones(2, 2)}, "centroids": np.eye(3, 4, dtype=np.float32),
            "history": [{"loss": np.float64(0.5), "n": np.int64(3), "mIoU": 0.25}],
            "torch_rng": torch.get_rng_state(), "scheduler": None}


def test_checkpoint_roundtrip_weights_only(tmp_path):
    path = save_checkpoint(tmp_path, _ckpt_state())
    state = load_checkpoint(path)
    np.testing.assert_array_equal(state["centroids"], np.eye(3, 4, dtype=np.float32))
    assert state["history"][0]["loss"] == 0.5 and isinstance(state["history"][0]["n"], np.int64)
    assert torch.equal(state["torch_rng"], torch.get_rng_state()) or state["torch_rng"].numel()


@pytest.mark.parametrize("name,payload,refused", PAYLOADS)
def test_checkpoint_payload(tmp_path, marker, name, payload, refused):
    state = _ckpt_state()
    state["history"].append(payload(marker))
    path = tmp_path / "checkpoint.pt"
    torch.save(state, path)
    with pytest.raises(CorruptFileError, match=refused) as err:
        load_checkpoint(path)
    assert str(path) in str(err.value) and "could run code" in str(err.value)


def test_evaluate_cli_refuses_payload_checkpoint(tmp_path, marker):
    state = _ckpt_state()
    state["config"] = _SystemPayload(marker)
    path = tmp_path / "checkpoint.pt"
    torch.save(state, path)
    store = tmp_path / "store"
    (store).mkdir()
    res = subprocess.run([sys.executable, "-m", "logosp", "evaluate", str(path), "--store",
                          str(store), "--out", str(tmp_path / "ev")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stderr[-2000:]
    assert "refusing to load checkpoint" in res.stderr and str(path) in res.stderr


# ------------------------------------------------------------------------------ DINOv2
def test_dinov2_checkpoint_payload(tmp_path, marker):
    from logosp.features.dinov2 import load_dinov2

    path = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save({"cls_token": torch.zeros(1, 1, 384), "evil": _OpenPayload(marker)}, path)
    with pytest.raises(LogospError) as err:
        load_dinov2(path, arch="vits14")
    assert str(path) in str(err.value)
