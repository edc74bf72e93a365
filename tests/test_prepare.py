"""``logosp prepare``: summary, failures listed, resume after a kill, and Ray workers giving
byte-identical shards."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import kill_group, own_process_group, wait_progress

from logosp.cli import main
from logosp.testing.layouts import scannet_sample_to_raw
from logosp.data.classes import SCANNET_CLASSES
from logosp.data.readers import get_reader
from logosp.data.scannet import ScanNetToolkitReader
from logosp.data.store import SceneStore
from logosp.distributed.prepare import prepare_dataset
from logosp.exceptions import ConfigError, InputError
from logosp.utils.progress import read_progress

REPO = Path(__file__).resolve().parents[1]
SCENES = [f"scene{i:04d}_00" for i in range(4)]


@pytest.fixture(scope="module")
def raw_root(shared_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("prepare_raw")
    s = shared_data / "scannet"
    scannet_sample_to_raw(s / "scene0000_00", s / "scannetv2-labels.combined.tsv", root, SCENES)
    return root


@pytest.fixture(scope="module")
def reference(raw_root, tmp_path_factory):
    """The store written in this process, one scene after another (no Ray)."""
    out = tmp_path_factory.mktemp("ref") / "store"
    reader = get_reader("scannet", raw_root, "raw", frame_stride=1)
    summary = prepare_dataset(reader, out, use_ray=False)
    return out, summary


def _shard_bytes(store: Path) -> dict:
    return {str(p.relative_to(store)): p.read_bytes()
            for p in sorted((store / "scenes").rglob("*")) if p.is_file()}


def test_summary_and_store_contents(reference, shared_data):
    out, s = reference
    assert (s["n_scenes"], s["n_written"], s["n_skipped"], s["n_failed"]) == (4, 4, 0, 0)
    assert s["n_points"] == 4 * 81369 and s["n_frames"] == 12
    tk = ScanNetToolkitReader(shared_data / "scannet").read("scene0000_00")
    counts = np.bincount(tk.labels + 1, minlength=21) * 4
    assert s["label_histogram"]["ignore"] == counts[0]
    assert [s["label_histogram"][n] for n in SCANNET_CLASSES] == counts[1:].tolist()
    store = SceneStore(out)
    assert store.names() == SCENES
    assert store.attrs["dataset"] == "scannet" and store.attrs["class_names"] == list(SCANNET_CLASSES)
    back = store.load("scene0002_00")
    np.testing.assert_array_equal(np.bincount(back.labels + 1, minlength=21), counts // 4)
    assert len(back.frames) == 3 and back.frames[1].depth.shape == (480, 640)


def test_cli_prints_summary_and_resumes(raw_root, tmp_path, capsys):
    out = tmp_path / "store"
    argv = ["prepare", "scannet", "--root", str(raw_root), "--out", str(out), "--no-ray",
            "--scenes", "scene0001_00,scene0003_00", "--no-frames"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "scenes: 2 (2 written, 0 already there, 0 failed)" in text
    assert "frames: 0" in text and "wall" in text and "ignore" in text
    assert main(argv) == 0
    assert "scenes: 2 (0 written, 2 already there, 0 failed)" in capsys.readouterr().out
    # Other reader options on the same store are refused rather than mixed in.
    assert main(argv[:-1] + ["--frame-stride", "5"]) == 2
    assert "prepared with" in capsys.readouterr().err
    # An option the reader does not take is named.
    assert main(["prepare", "semantickitti", "--root", str(raw_root), "--format", "npy",
                 "--out", str(tmp_path / "k"), "--frame-stride", "2"]) == 2
    assert "--frame-stride: does not apply" in capsys.readouterr().err


def test_failed_scene_is_listed_and_the_rest_go_on(raw_root, tmp_path, capsys):
    root = tmp_path / "raw"
    shutil.copytree(raw_root, root)
    ply = root / "scans" / "scene0001_00" / "scene0001_00_vh_clean_2.ply"
    good = ply.read_bytes()
    ply.write_bytes(good[:4000])
    out = tmp_path / "store"
    argv = ["prepare", "scannet", "--root", str(root), "--out", str(out), "--no-ray", "--no-frames"]
    assert main(argv) == 1
    text = capsys.readouterr().out
    assert "1 failed" in text and "scene0001_00: CorruptFileError" in text and "vh_clean_2.ply" in text
    assert SceneStore(out).names() == [s for s in SCENES if s != "scene0001_00"]
    ply.write_bytes(good)
    assert main(argv) == 0
    assert "scenes: 4 (1 written, 3 already there, 0 failed)" in capsys.readouterr().out


def test_bad_arguments(raw_root, tmp_path):
    reader = get_reader("scannet", raw_root, "raw")
    with pytest.raises(ConfigError, match="num_workers"):
        prepare_dataset(reader, tmp_path / "s", num_workers=0, use_ray=False)
    with pytest.raises(InputError, match="not scenes of split"):
        prepare_dataset(reader, tmp_path / "s", scene_ids=["scene9999_00"], use_ray=False)


def test_resume_after_kill_loses_and_duplicates_nothing(raw_root, reference, tmp_path):
    """SIGKILL ``logosp prepare`` once its marker says the second scene started: the store
    holds exactly the scenes the marker counts done (or one more, committed in the instant
    before the kill), and the rerun writes the rest, equal to an uninterrupted run."""
    out = tmp_path / "store"
    env = dict(os.environ, LOGOSP_NO_PROGRESS="1")
    cmd = [sys.executable, "-m", "logosp", "prepare", "scannet", "--root", str(raw_root),
           "--out", str(out), "--no-ray", "--frame-stride", "1"]
    with own_process_group(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE) as proc:
        wait_progress(out, lambda m: m["scenes_done"] >= 1, proc, timeout=120)
        kill_group(proc)
    at_kill = read_progress(out)
    done = at_kill["scenes_done"]
    assert at_kill["stage"] == "prepare scannet" and at_kill["scenes"] == len(SCENES)
    assert 1 <= done < len(SCENES) and at_kill["running"] == [SCENES[done]], at_kill
    killed_with = SceneStore(out).names()
    assert killed_with in (SCENES[:done], SCENES[:done + 1]), (at_kill, killed_with)
    reader = get_reader("scannet", raw_root, "raw", frame_stride=1)
    s = prepare_dataset(reader, out, use_ray=False)
    assert s["n_skipped"] == len(killed_with) and s["n_written"] == len(SCENES) - len(killed_with)
    assert SceneStore(out).names() == SCENES
    final = read_progress(out)
    assert (final["scenes_done"], final["running"]) == (len(SCENES), []), final
    assert not list(out.rglob("*.tmp")), "temporary files left behind"
    assert _shard_bytes(out) == _shard_bytes(reference[0])


@pytest.mark.ray
def test_two_ray_workers_give_byte_identical_shards(ray_local, raw_root, reference, tmp_path):
    reader = get_reader("scannet", raw_root, "raw", frame_stride=1)
    one = prepare_dataset(reader, tmp_path / "one", num_workers=1)
    two = prepare_dataset(reader, tmp_path / "two", num_workers=2)
    assert one["n_written"] == two["n_written"] == 4 and one["label_histogram"] == two["label_histogram"]
    ref = _shard_bytes(reference[0])
    assert _shard_bytes(tmp_path / "one") == ref
    assert _shard_bytes(tmp_path / "two") == ref
