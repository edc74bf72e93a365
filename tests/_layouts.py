"""Tiny datasets in their published layouts, built from the real samples in ../shared/data,
for the job tests: a few scenes of a few thousand points each, frames downscaled; and the
settings the job tests run the jobs with on them (``JOB_ENV``, ``COMMON``, ``OUTDOOR``,
``INDOOR``), shared by test_jobs.py and conftest.py's session fixtures.

The only module of the job tests that imports the layout writers (so that their move to a
testing module touches one import).
"""

from __future__ import annotations

import os
import pickle
import shutil
from pathlib import Path

import numpy as np

from logosp.testing import (render_depth, write_2d3ds_frame, write_nuscenes_raw,
                            write_s3dis_room, write_scannet_raw_scene)

__all__ = ["scannet_raw", "scannet_toolkit", "s3dis", "nuscenes_raw", "nuscenes_info",
           "semantickitti", "random_vits14", "JOB_ENV", "COMMON", "OUTDOOR", "INDOOR"]

N_POINTS = 3000  # per scene: enough for superpoints, small enough for 1-CPU training

#: The jobs' environment: no ``RAY_ADDRESS`` (``--workers 0`` runs in process) and no
#: ``LOGOSP_NO_PROGRESS`` (the jobs must stay quiet on a pipe by themselves).
JOB_ENV = {k: v for k, v in os.environ.items()
           if k not in ("RAY_ADDRESS", "LOGOSP_NO_PROGRESS")}
#: One epoch per phase, one growing round, small frames and few patterns.
COMMON = ["distill.epochs=1", "segment.epochs=1", "growing.rounds=1",
          "growing.epochs_per_round=1", "projection.input_size=[56,84]",
          "growing.m_first=16", "growing.m_last=16", "grouper.n_groups=12"]
#: Superpoints for the tiny outdoor scans and the tiny rooms.
OUTDOOR = ["superpoints.cluster_radius=1.0", "superpoints.min_points=3"]
INDOOR = ["superpoints.voxel_size=0.2"]


def random_vits14(path: Path) -> Path:
    """A randomly initialised ViT-S/14 saved as an official DINOv2 checkpoint."""
    import torch

    from logosp.features.dinov2 import ARCHS, DINOv2ViT, official_state_dict

    torch.manual_seed(0)
    torch.save(official_state_dict(DINOv2ViT(ARCHS["vits14"])), path)
    return path


def _subset(n: int, k: int, seed: int) -> np.ndarray:
    return np.sort(np.random.default_rng(seed).choice(n, size=min(k, n), replace=False))


def _image(path: Path, step: int) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"))[::step, ::step].copy()


def _scannet_sample(shared: Path):
    d = shared / "scannet" / "scene0000_00"
    with open(d / "scannet_infos.pkl", "rb") as fh:
        info = pickle.load(fh)[0]
    return d, info


# ----------------------------------------------------------------------------- ScanNet
def scannet_raw(shared: Path, root: Path, scenes=("scene0000_00", "scene0001_00",
                                                  "scene0002_00")) -> Path:
    """ScanNet v2 release layout: the real scan, subsampled differently per scene, its three
    real frames at 1/8 size with z-buffered depth; the last scene is the val split."""
    d, info = _scannet_sample(shared)
    vert = np.load(d / "vert.npy")
    nyu = np.load(d / "sem_label_nyu40.npy")
    inst = np.load(d / "ins_label.npy")
    align = np.asarray(info["annos"]["axis_align_matrix"], dtype=np.float64)
    inv = np.linalg.inv(align)
    raw_xyz = vert[:, :3].astype(np.float64) @ inv[:3, :3].T + inv[:3, 3]
    k = np.asarray(info["intrinsics"], dtype=np.float64)[:3, :3].copy()
    k[:2] /= 8
    images = [_image(d / "color" / Path(p).name, 8) for p in info["img_paths"]]
    poses = [np.asarray(p, dtype=np.float64) for p in info["extrinsics"]]
    for i, sid in enumerate(scenes):
        keep = _subset(len(vert), N_POINTS, i)
        xyz = raw_xyz[keep].astype(np.float32)
        frames = [(str(j), img, pose, render_depth(xyz, pose, k, img.shape[1], img.shape[0]))
                  for j, (img, pose) in enumerate(zip(images, poses))]
        write_scannet_raw_scene(root, sid, xyz=xyz, rgb=np.round(vert[keep, 3:6]).astype(np.uint8),
                                nyu40=nyu[keep], instances=inst[keep],
                                label_map_file=shared / "scannet" / "scannetv2-labels.combined.tsv",
                                axis_align=align, frames=frames, intrinsic_color=k,
                                intrinsic_depth=k)
    (root / "scannetv2_train.txt").write_text("\n".join(scenes[:-1]) + "\n")
    (root / "scannetv2_val.txt").write_text(scenes[-1] + "\n")
    return root


def scannet_toolkit(shared: Path, root: Path, scenes=("scene0000_00", "scene0001_00",
                                                      "scene0002_00")) -> Path:
    """Detection-toolkit layout (``<scene>/vert.npy`` + infos pickle + colour frames), the
    real sample subsampled per scene."""
    d, _ = _scannet_sample(shared)
    vert = np.load(d / "vert.npy")
    arrays = {n: np.load(d / n) for n in ("sem_label_nyu40.npy", "ins_label.npy")}
    for i, sid in enumerate(scenes):
        keep = _subset(len(vert), N_POINTS, i)
        out = root / sid
        (out / "color").mkdir(parents=True)
        np.save(out / "vert.npy", vert[keep])
        for name, a in arrays.items():
            np.save(out / name, a[keep])
        shutil.copy(d / "scannet_infos.pkl", out / "scannet_infos.pkl")
        for img in (d / "color").iterdir():
            shutil.copy(img, out / "color" / img.name)
    (root / "scannetv2_train.txt").write_text("\n".join(scenes[:-1]) + "\n")
    (root / "scannetv2_val.txt").write_text(scenes[-1] + "\n")
    return root


# ------------------------------------------------------------------------------- S3DIS
_NYU_TO_S3DIS = {1: "wall", 2: "floor", 22: "ceiling", 5: "chair", 7: "table", 14: "table",
                 6: "sofa", 8: "door", 9: "window", 10: "bookcase", 38: "beam", 40: "stairs"}


def s3dis(shared: Path, base: Path, rooms=((1, "office_1"), (2, "office_1"),
                                           (5, "office_1"))) -> Path:
    """``Stanford3dDataset_v1.2_Aligned_Version`` rooms (Annotations/<class>_<k>.txt) made
    from the real ScanNet scan (NYU40 classes renamed to S3DIS's), with 2D-3D-S frames from
    its real images at 1/8 size; Area 5 is the val split. Returns the Aligned_Version root."""
    from logosp.data.scannet import ScanNetToolkitReader

    d, _ = _scannet_sample(shared)
    scene = ScanNetToolkitReader(shared / "scannet").read("scene0000_00")
    nyu = np.load(d / "sem_label_nyu40.npy").astype(np.int64)
    inst = np.load(d / "ins_label.npy").astype(np.int64)
    root = base / "Stanford3dDataset_v1.2_Aligned_Version"
    frames_root = base / "Stanford2d3dDataset_noXYZ"
    for i, (area, room) in enumerate(rooms):
        keep = _subset(scene.n_points, N_POINTS, i)
        xyz = np.round(scene.xyz[keep].astype(np.float64), 3)
        objs = []
        for k in np.unique(inst[keep]):
            m = inst[keep] == k
            objs.append((_NYU_TO_S3DIS.get(int(nyu[keep][m][0]), "clutter"), xyz[m],
                         scene.rgb[keep][m]))
        write_s3dis_room(root, area, room, objs, alignment_angle=0)
        for j, f in enumerate(scene.frames):
            kk = f.intrinsics.copy()
            kk[:2] /= 8
            small = f.image[::8, ::8]
            depth = render_depth(xyz, f.cam_to_world, kk, small.shape[1], small.shape[0])
            write_2d3ds_frame(frames_root, f"area_{area}", room, "abc123", j, image=small,
                              intrinsics=kk, cam_to_world=f.cam_to_world, depth=depth)
    return root


# ----------------------------------------------------------------------------- nuScenes
def _synthetic_lidarseg(pts: np.ndarray) -> np.ndarray:
    """Made-up but deterministic lidarseg indices (the sample has none): height and
    distance bands as road / car / manmade, some noise and vegetation."""
    r = np.linalg.norm(pts[:, :2], axis=1)
    lab = np.where(pts[:, 2] < -1.5, 24, np.where(r < 10, 17, 28)).astype(np.uint8)
    lab[::97] = 0
    lab[::89] = 30
    return lab


#: Keyframes of the fixture: (token, scene); scene-0061/0553/0655 are mini_train, 0103
#: mini_val.
NUSCENES_SAMPLES = (("tok0061", "scene-0061"), ("tok0553", "scene-0553"),
                    ("tok0655", "scene-0655"), ("tok0103", "scene-0103"))


def _nuscenes_samples(shared: Path) -> list:
    from logosp.data.nuscenes import NUSCENES_CAMERAS

    d = shared / "nuscenes_demo"
    with open(next(d.glob("*.pkl")), "rb") as fh:
        info = pickle.load(fh)["data_list"][0]
    pts = np.fromfile(d / info["lidar_points"]["lidar_path"], np.float32).reshape(-1, 5)
    ego = np.asarray(info["ego2global"])
    samples = []
    for i, (tok, scene) in enumerate(NUSCENES_SAMPLES):
        keep = _subset(len(pts), N_POINTS, i)
        cams = {}
        for ch in NUSCENES_CAMERAS:
            c = info["images"][ch]
            k = np.asarray(c["cam2img"], dtype=np.float64)[:3, :3].copy()
            k[:2] /= 8
            cams[ch] = {"name": f"{tok}__{ch}.jpg", "image": _image(d / c["img_path"], 8),
                        "intrinsics": k, "cam2ego": np.asarray(c["cam2ego"]),
                        "ego2global": ego}
        samples.append({"token": tok, "scene": scene, "timestamp": 1532402927647951 + i,
                        "lidar_name": f"{tok}__LIDAR_TOP.pcd.bin", "points": pts[keep],
                        "lidarseg": _synthetic_lidarseg(pts[keep]),
                        "lidar2ego": np.asarray(info["lidar_points"]["lidar2ego"]),
                        "ego2global": ego, "cams": cams})
    return samples


def nuscenes_raw(shared: Path, root: Path, version: str = "v1.0-mini") -> Path:
    """The v1.0 release layout (json tables, sweeps, camera JPEGs at 1/8 size, lidarseg)
    of four keyframes made from the real sample: three mini_train scenes, one mini_val."""
    write_nuscenes_raw(root, version, _nuscenes_samples(shared))
    return root


def nuscenes_info(shared: Path, root: Path) -> Path:
    """The detection toolkit's info layout: ``nuscenes_infos_{train,val}.pkl`` with
    ``lidar_points``, ``images[CAM]`` (cam2img, lidar2cam) and lidarseg masks, the files
    under ``samples/`` as the toolkit keeps them."""
    from logosp.data.nuscenes import NuScenesReader

    raw = root / "_raw"
    nuscenes_raw(shared, raw)
    reader = NuScenesReader(raw)
    index = reader.index()
    lists = {"train": [], "val": []}
    for tok, scene in NUSCENES_SAMPLES:
        e = index[tok]
        lidar = Path(e["lidar"]).name
        (root / "samples" / "LIDAR_TOP").mkdir(parents=True, exist_ok=True)
        shutil.copy(raw / e["lidar"], root / "samples" / "LIDAR_TOP" / lidar)
        (root / "lidarseg").mkdir(exist_ok=True)
        mask = Path(e["lidarseg"]).name
        shutil.copy(raw / e["lidarseg"], root / "lidarseg" / mask)
        images = {}
        for ch, cam in e["cams"].items():
            (root / "samples" / ch).mkdir(parents=True, exist_ok=True)
            name = Path(cam["filename"]).name
            shutil.copy(raw / cam["filename"], root / "samples" / ch / name)
            images[ch] = {"img_path": name, "cam2img": cam["k"].tolist(),
                          "lidar2cam": np.linalg.inv(cam["cam_to_lidar"]).tolist()}
        entry = {"token": tok, "lidar_points": {"lidar_path": lidar, "num_pts_feats": 5},
                 "images": images, "pts_semantic_mask_path": f"lidarseg/{mask}"}
        lists["val" if scene == "scene-0103" else "train"].append(entry)
    for split, entries in lists.items():
        with open(root / f"nuscenes_infos_{split}.pkl", "wb") as fh:
            pickle.dump({"metainfo": {"version": "v1.0-mini"}, "data_list": entries}, fh)
    shutil.rmtree(raw)
    return root


# ------------------------------------------------------------------------ SemanticKITTI
#: Scans of the fixture: two in sequence 00 (train), the real one's id in 08 (val).
KITTI_SCANS = (("00", "000000"), ("00", "000001"), ("08", "000700"))

#: A KITTI-like colour camera at 1/4 size (310x94): P2 and the LiDAR-to-camera-0 Tr.
_K2 = np.array([[180.0, 0.0, 155.0], [0.0, 180.0, 47.0], [0.0, 0.0, 1.0]])
_TR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27]])
_P2_T = np.array([11.0, 0.05, 0.0015])  # P2[:, 3] = K @ (0.06, 0, 0.0015) m


def _kitti_calib_text() -> str:
    p2 = np.concatenate([_K2, _P2_T[:, None]], axis=1)
    p0 = np.concatenate([_K2, np.zeros((3, 1))], axis=1)
    row = lambda m: " ".join(f"{v:.9e}" for v in np.asarray(m).reshape(-1))  # noqa: E731
    return (f"P0: {row(p0)}\nP1: {row(p0)}\nP2: {row(p2)}\nP3: {row(p2)}\nTr: {row(_TR)}\n")


def _kitti_image(xyz: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """A made-up colour image of the scan (no KITTI image ships in the samples): each point
    seen by the camera splats its class colour, z-buffered; sky grey elsewhere."""
    rect = np.eye(4)
    rect[:3, 3] = np.linalg.solve(_K2, _P2_T)
    tr = np.eye(4)
    tr[:3] = _TR
    l2c = rect @ tr
    p = xyz.astype(np.float64) @ l2c[:3, :3].T + l2c[:3, 3]
    h, w = 94, 310
    img = np.full((h, w, 3), 170, np.uint8)
    front = p[:, 2] > 0.5
    u = np.floor(_K2[0, 0] * p[front, 0] / p[front, 2] + _K2[0, 2]).astype(int)
    v = np.floor(_K2[1, 1] * p[front, 1] / p[front, 2] + _K2[1, 2]).astype(int)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    palette = np.random.default_rng(7).integers(0, 255, (21, 3)).astype(np.uint8)
    order = np.argsort(-p[front, 2][ok])  # far first, near last wins
    uu, vv, ll = u[ok][order], v[ok][order], labels[front][ok][order]
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            img[np.clip(vv + dv, 0, h - 1), np.clip(uu + du, 0, w - 1)] = palette[ll]
    return img


def semantickitti(shared: Path, root: Path, *, images: bool = True) -> Path:
    """The official odometry layout (velodyne .bin with remission, .label raw ids) of three
    scans made from the real sample; with ``images`` also ``image_2/*.png`` + ``calib.txt``."""
    from PIL import Image

    from logosp.data.semantickitti import SEMANTICKITTI_LEARNING_MAP

    src = shared / "semantickitti" / "sequences" / "08"
    pts = np.load(src / "000700_points.npy")
    # The sample's points are not centred on the sensor (y about -100 m): centre them so
    # that the made-up camera at the origin looks into the scan.
    pts = (pts - np.array([np.median(pts[:, 0]), np.median(pts[:, 1]), 0.0])).astype(np.float32)
    learn = np.load(src / "000700_labels.npy").reshape(-1)
    inv = {}
    for raw, lid in sorted(SEMANTICKITTI_LEARNING_MAP.items()):
        inv.setdefault(lid, raw)
    for i, (seq, frame) in enumerate(KITTI_SCANS):
        # Points near the sensor: the camera sees a good share of a small subset.
        near = np.flatnonzero(np.linalg.norm(pts, axis=1) < 30)
        keep = near[_subset(len(near), N_POINTS, i)]
        rng = np.random.default_rng(i)
        d = root / "sequences" / seq
        (d / "velodyne").mkdir(parents=True, exist_ok=True)
        (d / "labels").mkdir(exist_ok=True)
        rem = rng.random(len(keep)).astype(np.float32)
        np.concatenate([pts[keep], rem[:, None]], axis=1).astype(np.float32).tofile(
            d / "velodyne" / f"{frame}.bin")
        raw = np.array([inv[int(v)] for v in learn[keep]], dtype=np.uint32)
        raw.tofile(d / "labels" / f"{frame}.label")
        if images:
            (d / "image_2").mkdir(exist_ok=True)
            Image.fromarray(_kitti_image(pts[keep], learn[keep])).save(d / "image_2" / f"{frame}.png")
            (d / "calib.txt").write_text(_kitti_calib_text())
    return root
