"""``logosp features``: refuses without weights, writes float16 features with their meta,
resumes after a kill, and gives identical features with 1 and 2 Ray workers."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import kill_group, own_process_group, require_module, wait_progress
import torch

from logosp.cli import main
from logosp.config import get_preset
from logosp.data.store import SceneStore
from logosp.data.synthetic import make_room
from logosp.distributed.features import FEATURE_KEYS, extract_store_features
from logosp.exceptions import InputError
from logosp.utils.progress import read_progress

REPO = Path(__file__).resolve().parents[1]
N_SCENES = 6


@pytest.fixture(scope="module")
def demo_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo_store") / "store"
    store = SceneStore(root)
    for seed in range(N_SCENES):
        store.write(make_room(seed, n_points=4000, n_frames=4, image_size=(84, 112),
                              name=f"room_{seed}"))
    return root


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    """A randomly initialised 2-layer DINOv2 saved as a Hugging Face folder."""
    transformers = require_module("transformers")
    torch.manual_seed(0)
    cfg = transformers.Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                                    image_size=56, patch_size=14)
    out = tmp_path_factory.mktemp("weights") / "dinov2-tiny"
    transformers.Dinov2Model(cfg).eval().save_pretrained(out)
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _arrays(root: Path) -> dict:
    store = SceneStore(root, create=False)
    return {(n, k): store.load_array(n, k) for n in store.names() for k in FEATURE_KEYS}


def _cli(store, *extra):
    return main(["features", "demo", "--store", str(store), *extra])


def test_refuses_without_weights(demo_store, capsys):
    assert _cli(demo_store, "--no-ray") == 2
    err = capsys.readouterr().err
    assert "no --weights given" in err and "--encoder handcrafted" in err
    assert not any((demo_store / "scenes").glob("*/features.parquet"))
    assert _cli(demo_store, "--no-ray", "--encoder", "handcrafted", "--weights", "x.pth") == 2
    missing = demo_store.parent / "nope.pth"
    assert _cli(demo_store, "--no-ray", "--weights", str(missing)) == 2
    assert "nope.pth: no such file" in capsys.readouterr().err


def test_handcrafted_in_process(demo_store, tmp_path, capsys):
    store = _copy(demo_store, tmp_path / "s")
    assert _cli(store, "--no-ray", "--encoder", "handcrafted", "--scenes", "room_0,room_1",
                "--json", str(tmp_path / "summary.json")) == 0
    out = capsys.readouterr().out
    assert "2 scenes done (2 computed, 0 already done), 0 failed" in out
    assert "with a view" in out and "without (no target)" in out
    s = SceneStore(store, create=False)
    feats, views, mask = (s.load_array("room_0", k) for k in FEATURE_KEYS)
    assert feats.dtype == np.float16 and feats.shape == (4000, 384)
    assert views.dtype == np.int32 and mask.dtype == bool
    np.testing.assert_array_equal(mask, views > 0)
    assert 0.3 < mask.mean() <= 1.0
    assert np.all(feats[~mask] == 0) and np.abs(feats[mask].astype(np.float32)).sum(1).min() > 0
    meta = s.array_meta("room_0", "features")
    # `logosp features demo` reads the demo preset's projection settings (the one source).
    assert meta["encoder"].startswith("handcrafted")
    assert meta["projection"]["border"] == get_preset("demo-paper").projection.border == 4
    assert meta["projection"]["depth_ratio"] == 0.25
    assert not s.has_array("room_2", "features")
    # Rerun: nothing recomputed. Other settings: recomputed.
    assert _cli(store, "--no-ray", "--encoder", "handcrafted", "--scenes", "room_0") == 0
    assert "(0 computed, 1 already done)" in capsys.readouterr().out
    assert _cli(store, "--no-ray", "--encoder", "handcrafted", "--scenes", "room_0",
                "--border", "5") == 0
    assert "(1 computed, 0 already done)" in capsys.readouterr().out


def test_validation_before_any_task(demo_store):
    with pytest.raises(InputError, match="not in the store"):
        extract_store_features(demo_store, encoder="handcrafted", names=["nope"], use_ray=False)
    with pytest.raises(InputError, match="mode"):
        extract_store_features(demo_store, encoder="handcrafted", mode="cubic", use_ray=False)
    with pytest.raises(InputError, match="weights"):
        extract_store_features(demo_store, encoder="dinov2", use_ray=False)


@pytest.mark.ray
def test_two_workers_resumable_and_identical_to_one(ray_local, demo_store, tiny_weights,
                                                    tmp_path, capsys):
    args = ("--weights", str(tiny_weights), "--arch", "auto")
    one = _copy(demo_store, tmp_path / "one")
    two = _copy(demo_store, tmp_path / "two")
    assert _cli(one, *args, "--workers", "1") == 0
    assert f"{N_SCENES} computed" in capsys.readouterr().out
    assert _cli(two, *args, "--workers", "2") == 0
    out = capsys.readouterr().out
    assert f"({N_SCENES} computed, 0 already done), 0 failed" in out
    assert "encoder dinov2-hf-dinov2 (weights sha256" in out
    ref = _arrays(one)
    got = _arrays(two)
    assert ref.keys() == got.keys()
    for key in ref:
        np.testing.assert_array_equal(got[key], ref[key], err_msg=str(key))
    # What a kill leaves behind: a scene with features but no mask, a truncated shard, and
    # an orphaned temporary file. The rerun redoes exactly those two scenes.
    scenes = two / "scenes"
    (scenes / "room_1" / "feature_mask.parquet").unlink()
    shard = scenes / "room_4" / "features.parquet"
    shard.write_bytes(shard.read_bytes()[:100])
    (scenes / "room_2" / ".features.parquet.dead.tmp").write_bytes(b"partial")
    assert _cli(two, *args, "--workers", "2") == 0
    assert f"(2 computed, {N_SCENES - 2} already done)" in capsys.readouterr().out
    for key, val in _arrays(two).items():
        np.testing.assert_array_equal(val, ref[key], err_msg=str(key))


def _done(root: Path) -> int:
    return len(list((root / "scenes").glob("*/feature_mask.parquet")))


@pytest.mark.ray
@pytest.mark.slow
def test_resumes_after_kill(ray_local, demo_store, tiny_weights, tmp_path):
    """Kill the driver process mid-run (SIGKILL), rerun, and get the full result."""
    store = _copy(demo_store, tmp_path / "killed")
    ref_store = _copy(demo_store, tmp_path / "ref")
    # Full-size frames (batch 1) keep each scene busy long enough to kill mid-run.
    args = ["--weights", str(tiny_weights), "--arch", "auto", "--workers", "2",
            "--batch-size", "1"]
    env = dict(os.environ, RAY_ADDRESS=ray_local.get_runtime_context().gcs_address,
               LOGOSP_NO_PROGRESS="1", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "logosp", "features", "demo", "--store", str(store), *args]
    with own_process_group(cmd, env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE) as proc:
        wait_progress(store, lambda m: m["stage"] == "features" and m["scenes_done"] >= 1,
                      proc, timeout=120)
        kill_group(proc)
    at_kill = read_progress(store)  # the driver's last marker: where the kill landed
    assert at_kill["stage"] == "features" and at_kill["scenes"] == N_SCENES, at_kill
    assert 1 <= at_kill["scenes_done"] < N_SCENES and at_kill["running"], at_kill
    # Scenes in flight at the kill may still be written by their workers; no other.
    done = _done(store)
    assert at_kill["scenes_done"] <= done <= at_kill["scenes_done"] + len(at_kill["running"])
    assert done < N_SCENES, f"{done} scenes done when killed"
    assert _cli(store, *args) == 0
    assert _cli(ref_store, *args) == 0
    ref = _arrays(ref_store)
    for key, val in _arrays(store).items():
        np.testing.assert_array_equal(val, ref[key], err_msg=str(key))
