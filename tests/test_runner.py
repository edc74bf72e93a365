"""The one job runner: a dataset added to the registry inside this test runs end to end
through the same command line as the built-in jobs, and ``logosp run`` as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from logosp.cli.run import job_main
from logosp.data.registry import Dataset, dataset_names, get_dataset, register, unregister
from logosp.data.scene import Scene
from logosp.exceptions import ConfigError, InputError

REPO = Path(__file__).resolve().parents[1]
TOY_CLASSES = ("wall", "floor", "other")


class QuadrantReader:
    """A toy layout: ``ROOT/<scene>.npz`` with ``xyz``, ``rgb`` and ``labels`` arrays."""

    dataset = "toy"
    format = "npz"
    splits = ("train", "val", "all")

    def __init__(self, root, *, flip: bool = False):
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"root: {self.root} is not a directory")
        self.flip = bool(flip)

    def options(self) -> dict:
        return {"flip": self.flip}

    def scene_ids(self, split: str = "all") -> list:
        names = sorted(p.stem for p in self.root.glob("*.npz"))
        return {"train": names[:-1], "val": names[-1:], "all": names}[split]

    def has_frames(self, scene_ids) -> bool:
        return False

    def read(self, scene_id: str) -> Scene:
        with np.load(self.root / f"{scene_id}.npz") as z:
            xyz = z["xyz"] * (-1 if self.flip else 1)
            return Scene(name=scene_id, xyz=xyz, rgb=z["rgb"], labels=z["labels"],
                         class_names=TOY_CLASSES)


def _detect(root: Path):
    return "npz" if any(root.glob("*.npz")) else None


@pytest.fixture()
def toy(shared_data, tmp_path):
    """Four quadrants of the real ScanNet sample as a registered dataset ``toy``."""
    src = shared_data / "scannet" / "scene0000_00"
    vert = np.load(src / "vert.npy")
    nyu = np.load(src / "sem_label_nyu40.npy").astype(np.int64)
    labels = np.where(nyu == 1, 0, np.where(nyu == 2, 1, np.where(nyu > 0, 2, -1)))
    root = tmp_path / "toy"
    root.mkdir()
    mx, my = np.median(vert[:, 0]), np.median(vert[:, 1])
    for i, (sx, sy) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        keep = ((vert[:, 0] >= mx) == sx) & ((vert[:, 1] >= my) == sy)
        np.savez(root / f"quad{i}.npz", xyz=vert[keep, :3].astype(np.float32),
                 rgb=vert[keep, 3:6].astype(np.uint8), labels=labels[keep])
    register(Dataset(name="toy", title="ScanNet quadrants", formats={"npz": QuadrantReader},
                     detect=_detect, looked_for="*.npz scenes", splits=("train", "val"),
                     classes=TOY_CLASSES, frames=False,
                     preset={"grouper.n_groups": 6, "growing.m_first": 16,
                             "growing.m_last": 12}))
    yield root
    unregister("toy")


def test_a_registered_dataset_runs_end_to_end_through_the_job_command_line(toy, tmp_path,
                                                                           capsys):
    assert "toy" in dataset_names() and get_dataset("toy").capabilities()["frames"] is False
    out = tmp_path / "out"
    argv = ["--root", toy, "--out", out, "--workers", "0", "--train-workers", "0",
            "--option", "flip=true", "--views", "1",
            *sum((["--set", s] for s in ("segment.epochs=1", "growing.rounds=1",
                                         "growing.epochs_per_round=1",
                                         "superpoints.voxel_size=0.1")), [])]
    assert job_main("toy", [str(a) for a in argv]) == 0
    text = capsys.readouterr().out
    m = json.loads((out / "metrics.json").read_text())
    assert m["dataset"] == "toy" and m["preset"] == "toy-paper" and m["format"] == "npz"
    assert (m["n_train_scenes"], m["n_eval_scenes"]) == (3, 1) and 0 <= m["mIoU"] <= 1
    assert set(m["per_class_iou"]) == set(TOY_CLASSES)
    # No frames: the one rule (colour and normal descriptors, no distillation).
    assert m["distillation"] is False and m["stages"]["features"]["without_frames"] == [
        "quad0", "quad1", "quad2"]
    for stage in ("prepare train", "prepare val", "features", "superpoints", "evaluate",
                  "predict"):
        assert f"{stage}: " in text and m["stages"][stage]["failed"] == 0, stage
    run = out / m["run"]
    assert m["run"].startswith("runs/") and (run / "checkpoint.pt").is_file()
    cfg = (run / "config.yaml").read_text()
    assert "n_groups: 6" in cfg and "m_last: 12" in cfg
    pred = np.load(out / "pred" / "quad3.npy")
    assert pred.shape == (np.load(toy / "quad3.npz")["labels"].shape[0],)
    assert (out / "views" / "quad3.html").is_file()
    assert json.loads((out / "failures.json").read_text()) == []
    # The store recorded the reader option; a rerun resumes every stage.
    assert job_main("toy", [str(a) for a in argv]) == 0
    again = capsys.readouterr().out
    assert "superpoints: 3 scenes: 0 done, 3 already done" in again and ": epoch" not in again


def test_registry_refuses_what_it_cannot_run(toy, tmp_path, capsys):
    with pytest.raises(ConfigError, match="registered already"):
        register(get_dataset("toy"))
    with pytest.raises(ConfigError, match="lower case"):
        register(Dataset(name="Toy-2", title="x", formats={"npz": QuadrantReader}))
    code = job_main("toy", ["--root", str(tmp_path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and f"{tmp_path}: no toy data found (looked for *.npz scenes)" in err
    assert not (tmp_path / "o").exists()


def _logosp(*args, timeout=300):
    exe = Path(sys.executable).with_name("logosp")
    return subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def test_logosp_run_is_the_job_command(tmp_path):
    """``logosp run`` from the installed entry point: the same options and plan as
    ``jobs/<name>.py``, examples in its help, the exit status of a bad input."""
    res = _logosp("run", "--help")
    assert res.returncode == 0 and "logosp run demo --out out/demo" in res.stdout
    res = _logosp("run", "nuscenes", "--help")
    assert res.returncode == 0 and "--version" in res.stdout and "--max-failed" in res.stdout
    out = tmp_path / "demo"
    res = _logosp("run", "demo", "--out", out, "--scenes", "2", "--check")
    assert res.returncode == 0, res.stderr
    assert "splits    train=train (2 scenes), eval=val (2 scenes)" in res.stdout
    assert "features  handcrafted" in res.stdout and not out.exists()
    res = _logosp("run", "scans", "--root", tmp_path, "--out", out, "--classes", "0")
    assert res.returncode == 2 and "--classes" in res.stderr and res.stderr.count("\n") == 1
