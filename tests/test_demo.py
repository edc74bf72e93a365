"""The demo job end to end: grouping only, the full method, kill and resume, Ray Jobs."""

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
from conftest import kill_group, own_process_group, tiny_demo_cmd, wait_progress

from logosp.data.classes import DEMO_CLASSES
from logosp.exceptions import ConfigError
from logosp.pipeline.demo import run_demo
from logosp.training.logs import history_length
from logosp.utils.progress import read_progress

# One torch thread, as conftest's tiny_demo_ref that the kill test resumes to: the same
# float sums (this module's import comes before conftest's session fixture sets it).
ENV = {**os.environ, "LOGOSP_NO_PROGRESS": "1", "LOGOSP_TORCH_THREADS": "1"}


def _demo(out, *extra, check=True):
    return subprocess.run(tiny_demo_cmd(out, *extra), env=ENV, capture_output=True, text=True,
                          check=check)


def _page_data(path) -> dict:
    """The arrays' header of a viewer page (the JSON block it embeds)."""
    html = Path(path).read_text(encoding="utf-8")
    return json.loads(re.search(r'id="logosp-data">(.*?)</script>', html, re.S).group(1))


def test_grouping_only_beats_kmeans_xyzrgb(tmp_path):
    m = run_demo(tmp_path, n_scenes=6, n_points=12000, n_frames=6, image_size=(90, 120),
                 train=False, verbose=False)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["mIoU"] == pytest.approx(m["mIoU"])
    for key in ("method", "OA", "mAcc", "mIoU", "per_class_iou", "baselines"):
        assert key in saved
    assert set(saved["per_class_iou"]) == set(DEMO_CLASSES)
    assert 0 <= saved["OA"] <= 1 and 0 <= saved["mIoU"] <= 1
    base = saved["baselines"]["kmeans_xyzrgb"]["mIoU"]
    assert saved["mIoU"] > base + 0.03, (saved["mIoU"], base)
    for suffix in ("pred", "gt", "superpoints"):
        assert (tmp_path / f"room_0000_{suffix}.ply").stat().st_size > 1000
    # The same room's page: the projected features' prediction, its superpoints, patterns.
    page = _page_data(tmp_path / "view.html")
    assert page["name"] == "room_0000" and page["n_points"] == 12000
    assert [m for m, _ in page["modes"]] == ["rgb", "prediction", "ground_truth",
                                             "superpoints", "patterns"]
    # A rerun resumes every finished stage and gives the same numbers.
    again = run_demo(tmp_path, n_scenes=6, n_points=12000, n_frames=6, image_size=(90, 120),
                     train=False, verbose=False)
    assert again["mIoU"] == m["mIoU"]
    for stage in ("prepare train", "features", "superpoints"):
        assert again["stages"][stage]["done"] == 0 and again["stages"][stage]["skipped"] == 6


def test_bad_arguments_fail_cleanly(tmp_path):
    with pytest.raises(ConfigError, match="grouper"):
        run_demo(tmp_path, grouper="spectral")
    with pytest.raises(ConfigError, match="demo-\\* preset"):
        run_demo(tmp_path, preset="scannet-paper")
    res = _demo(tmp_path / "x", "--preset", "nope", check=False)
    assert res.returncode == 2 and "unknown preset" in res.stderr
    assert res.stderr.count("\n") <= 2, res.stderr


@pytest.mark.slow
def test_kill_and_resume_gives_the_same_metrics(tiny_demo_ref, tmp_path):
    ref, want = tiny_demo_ref  # the uninterrupted run (shared with test_faults.py's kills)
    # The held-out room's page, with the trained network's prediction and patterns.
    page = _page_data(ref / "view.html")
    assert page["name"] == "room_0003" and "prediction" in [m for m, _ in page["modes"]]
    assert page["metrics"]["mIoU"] > 0 and page["class_names"] == list(DEMO_CLASSES)
    for key in ("method", "OA", "mAcc", "mIoU", "per_class_iou", "pseudo_labels", "baselines",
                "grouper", "encoder", "schedule", "seconds"):
        assert key in want

    out = tmp_path / "killed"
    # Reuse the rooms, features and superpoints: only training is interrupted.
    shutil.copytree(ref / "store", out / "store")
    run = out / want["run"]  # the same configuration trains in the same run folder
    with own_process_group(tiny_demo_cmd(out), env=ENV, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL) as proc:
        # The run folder's marker after the first distillation epoch's checkpoint.
        wait_progress(run, lambda m: m["stage"] == "distill" and m.get("epochs_done", 0) >= 1,
                      proc)
        kill_group(proc)
    at_kill = read_progress(run)
    epochs = at_kill["epochs"]
    assert at_kill["stage"] == "distill" and 1 <= at_kill["epoch"] < epochs == 3, at_kill
    assert history_length(run) == at_kill["epochs_done"] == at_kill["epoch"]
    assert not (out / "metrics.json").exists()
    res = _demo(out)
    # It resumes from the epoch the marker said was checkpointed, not from the start.
    assert (f"resuming at ('distill', -1) (checkpoint: distill round -1 epoch "
            f"{at_kill['epoch']})") in res.stdout, res.stdout[-2000:]
    assert history_length(run) == history_length(ref / want["run"])
    got = json.loads((out / "metrics.json").read_text())
    for key in ("OA", "mAcc", "mIoU"):
        assert got[key] == pytest.approx(want[key], abs=1e-9), key
        assert got["pseudo_labels"][key] == pytest.approx(want["pseudo_labels"][key], abs=1e-9)


@pytest.mark.ray
@pytest.mark.slow
def test_ray_job_submit_runs_the_demo_on_ray_train(tiny_demo_ray_train):
    # conftest's submitted job (test_faults.py's killed Ray Train worker resumes to it too)
    out, m = tiny_demo_ray_train
    assert 0 < m["mIoU"] <= 1 and m["pseudo_labels"]["mIoU"] > 0
    assert (out / m["run"] / "ray_train").is_dir()


def test_demo_uses_dinov2_when_weights_are_given(tmp_path):
    """A randomly initialised ViT-S/14 saved as an official checkpoint stands in for the real
    weights (none can be downloaded here); metrics.json records the encoder used."""
    import torch

    from logosp.features.dinov2 import ARCHS, DINOv2ViT, official_state_dict

    torch.manual_seed(0)
    weights = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(official_state_dict(DINOv2ViT(ARCHS["vits14"])), weights)
    m = run_demo(tmp_path / "out", n_scenes=3, n_val=1, n_points=4000, n_frames=2,
                 image_size=(56, 84), weights=str(weights), train=False, verbose=False,
                 overrides=["growing.m_last=8", "grouper.n_groups=12"])
    assert m["encoder"] == "dinov2"
    from logosp.data.store import SceneStore

    meta = SceneStore(tmp_path / "out" / "store").array_meta("room_0000", "features")
    assert "dinov2" in json.dumps(meta)
    assert run_demo(tmp_path / "hc", n_scenes=3, n_val=1, n_points=4000, n_frames=2,
                    image_size=(56, 84), train=False, verbose=False,
                    overrides=["growing.m_last=8", "grouper.n_groups=12"]
                    )["encoder"] == "handcrafted"
