"""Writers of the datasets' own raw layouts, from arrays (test support).

Tests and benchmarks use these to turn the real samples (shipped in toolkit formats) into
the layouts the owners publish, then read them back with the readers. The readers never
use this module, so a reader is checked against files, not against its own writer's code.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from logosp.data.scannet import read_scannet_label_map
from logosp.exceptions import InputError
from logosp.utils.atomic import atomic_path, atomic_write_bytes, atomic_write_text

__all__ = [
    "write_ply",
    "write_png_uint16",
    "write_scannet_raw_scene",
    "write_s3dis_room",
    "write_2d3ds_frame",
    "write_nuscenes_raw",
    "render_depth",
    "scannet_sample_to_raw",
]


def write_ply(path, xyz, rgb=None, *, faces=None, alpha: bool = True, binary: bool = True) -> None:
    """Write a PLY mesh/point cloud with ScanNet's vertex layout, atomically.

    Parameters
    ----------
    path : str or PathLike
    xyz : array-like of shape (n_vertices, 3)
        Stored as float32 ``x y z``.
    rgb : array-like of shape (n_vertices, 3), dtype uint8, optional
        Stored as uchar ``red green blue`` (plus ``alpha`` = 255 when ``alpha``).
    faces : array-like of shape (n_faces, 3), optional
        Triangle vertex indices, stored as ``vertex_indices`` lists.
    alpha : bool, default=True
    binary : bool, default=True
        Binary little endian (as ScanNet ships) or ascii.
    """
    from plyfile import PlyData, PlyElement

    xyz = np.asarray(xyz, dtype=np.float32)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"xyz: expected shape (n_vertices, 3), got {xyz.shape}")
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != xyz.shape:
            raise InputError(f"rgb: expected shape {xyz.shape}, got {rgb.shape}")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")] + ([("alpha", "u1")] if alpha else [])
    vert = np.empty(len(xyz), dtype=fields)
    vert["x"], vert["y"], vert["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if rgb is not None:
        rgb = rgb.astype(np.uint8)
        vert["red"], vert["green"], vert["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        if alpha:
            vert["alpha"] = 255
    elements = [PlyElement.describe(vert, "vertex")]
    if faces is not None:
        faces = np.asarray(faces, dtype=np.int32)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise InputError(f"faces: expected shape (n_faces, 3), got {faces.shape}")
        fa = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,))])
        fa["vertex_indices"] = faces
        elements.append(PlyElement.describe(fa, "face", len_types={"vertex_indices": "u1"},
                                            val_types={"vertex_indices": "i4"}))
    with atomic_path(path) as tmp:
        PlyData(elements, text=not binary, byte_order="<").write(str(tmp))


def write_png_uint16(path, array) -> None:
    """Write an (H, W) uint16 array as a 16-bit grey PNG, atomically."""
    from PIL import Image

    array = np.asarray(array)
    if array.ndim != 2 or array.dtype != np.uint16:
        raise InputError(f"array: expected (H, W) uint16, got {array.shape} {array.dtype}")
    with atomic_path(path) as tmp:
        Image.fromarray(array).save(tmp, format="PNG")


def _save_image(path, image, fmt: str) -> None:
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(np.asarray(image, dtype=np.uint8)).save(tmp, format=fmt, quality=95)


def _matrix_text(m) -> str:
    return "\n".join(" ".join(f"{v:.9g}" for v in row) for row in np.asarray(m)) + "\n"


def render_depth(xyz, cam_to_world, intrinsics, width: int, height: int) -> np.ndarray:
    """Z-buffer the points into a (height, width) float32 depth map in metres (0 = empty).

    Pixels are indexed by ``floor(u), floor(v)`` of the projection ``K [R|t]^-1 x``.
    """
    wc = np.linalg.inv(np.asarray(cam_to_world, dtype=np.float64))
    p = np.asarray(xyz, dtype=np.float64) @ wc[:3, :3].T + wc[:3, 3]
    z = p[:, 2]
    front = z > 1e-3
    k = np.asarray(intrinsics, dtype=np.float64)[:3, :3]
    u = np.floor(k[0, 0] * p[front, 0] / z[front] + k[0, 2]).astype(np.int64)
    v = np.floor(k[1, 1] * p[front, 1] / z[front] + k[1, 2]).astype(np.int64)
    zf = z[front]
    ok = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    depth = np.full(height * width, np.inf)
    np.minimum.at(depth, v[ok] * width + u[ok], zf[ok])
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(height, width).astype(np.float32)


def write_scannet_raw_scene(root, scene_id: str, *, xyz, rgb, nyu40, instances,
                            label_map_file, axis_align: Optional[np.ndarray] = None,
                            faces=None, frames=(), intrinsic_color=None,
                            intrinsic_depth=None) -> Path:
    """Write one scene in the ScanNet v2 release layout under ``root/scans/<scene_id>``.

    Parameters
    ----------
    xyz : ndarray of shape (N, 3)
        Vertices in the raw mesh frame (what ``_vh_clean_2.ply`` holds).
    rgb : ndarray of shape (N, 3), dtype uint8
    nyu40 : ndarray of shape (N,)
        NYU40 id per vertex, 0 = unannotated.
    instances : ndarray of shape (N,)
        Object id per vertex. Every (object, NYU40 id) pair becomes one segment and, when the
        id is not 0, one aggregation group labelled with a raw category of that NYU40 id taken
        from ``label_map_file``.
    label_map_file : path
        ``scannetv2-labels.combined.tsv``; copied to ``root``.
    axis_align : ndarray of shape (4, 4), optional
        Written as ``axisAlignment`` in ``<scene>.txt``.
    frames : iterable of (stem, image uint8 (H, W, 3), cam_to_world (4, 4), depth_m or None)
        Written as ``color/<stem>.jpg``, ``pose/<stem>.txt``, ``depth/<stem>.png`` (mm).
    intrinsic_color, intrinsic_depth : ndarray of shape (3, 3) or (4, 4), optional
    """
    root = Path(root)
    d = root / "scans" / scene_id
    d.mkdir(parents=True, exist_ok=True)
    tsv = Path(label_map_file)
    target_tsv = root / tsv.name
    if not target_tsv.is_file():
        atomic_write_bytes(target_tsv, tsv.read_bytes())
    mapping = read_scannet_label_map(tsv)
    raw_of = {}
    for raw, nyu in mapping.items():
        raw_of.setdefault(nyu, raw)
    write_ply(d / f"{scene_id}_vh_clean_2.ply", xyz, rgb, faces=faces)
    nyu40 = np.asarray(nyu40, dtype=np.int64)
    instances = np.asarray(instances, dtype=np.int64)
    pairs, seg = np.unique(np.stack([instances, nyu40], axis=1), axis=0, return_inverse=True)
    seg = seg.reshape(-1)
    atomic_write_text(d / f"{scene_id}_vh_clean_2.0.010000.segs.json", json.dumps(
        {"params": {"kThresh": "0.0001", "segMinVerts": "20", "minPoints": "750"},
         "sceneId": f"{scene_id}_vh_clean_2", "segIndices": seg.tolist()}))
    groups = []
    for sid, (inst, nyu) in enumerate(pairs.tolist()):
        if nyu == 0:
            continue
        groups.append({"id": len(groups), "objectId": len(groups), "segments": [sid],
                       "label": raw_of[nyu]})
    atomic_write_text(d / f"{scene_id}.aggregation.json", json.dumps(
        {"sceneId": f"scannet.{scene_id}", "appId": "Aggregator.v2",
         "segGroups": groups, "segmentsFile": f"scannet.{scene_id}_vh_clean_2.0.010000.segs.json"}))
    meta = ["colorHeight = 968", "colorWidth = 1296", "depthHeight = 480", "depthWidth = 640"]
    if axis_align is not None:
        meta.insert(0, "axisAlignment = " + " ".join(f"{v:.9g}" for v in np.asarray(axis_align).reshape(-1)))
    atomic_write_text(d / f"{scene_id}.txt", "\n".join(meta) + "\n")
    frames = list(frames)
    if frames:
        for name, k in (("intrinsic_color.txt", intrinsic_color), ("intrinsic_depth.txt", intrinsic_depth)):
            if k is not None:
                k4 = np.eye(4)
                k4[:3, :3] = np.asarray(k)[:3, :3]
                atomic_write_text(d / "intrinsic" / name, _matrix_text(k4))
        for stem, image, pose, depth in frames:
            _save_image(d / "color" / f"{stem}.jpg", image, "JPEG")
            atomic_write_text(d / "pose" / f"{stem}.txt", _matrix_text(pose))
            if depth is not None:
                write_png_uint16(d / "depth" / f"{stem}.png",
                                 np.round(np.asarray(depth) * 1000.0).astype(np.uint16))
    return d


def write_s3dis_room(root, area: int, room: str, objects, *, alignment_angle=None) -> Path:
    """Write a room as ``root/Area_<area>/<room>/Annotations/<class>_<k>.txt`` files.

    Parameters
    ----------
    objects : iterable of (class_name, xyz (n, 3), rgb (n, 3))
        Numbered per class in the given order.
    alignment_angle : float, optional
        Appended to ``Area_<area>_alignmentAngle.txt``.
    """
    d = Path(root) / f"Area_{area}" / room
    counts = {}
    whole = []
    for cls, xyz, rgb in objects:
        counts[cls] = counts.get(cls, 0) + 1
        rows = np.concatenate([np.asarray(xyz, np.float64), np.asarray(rgb, np.float64)], axis=1)
        text = "\n".join(f"{r[0]:.3f} {r[1]:.3f} {r[2]:.3f} {int(r[3])} {int(r[4])} {int(r[5])}"
                         for r in rows) + "\n"
        whole.append(text)
        atomic_write_text(d / "Annotations" / f"{cls}_{counts[cls]}.txt", text)
    atomic_write_text(d / f"{room}.txt", "".join(whole))
    if alignment_angle is not None:
        angles = Path(root) / f"Area_{area}" / f"Area_{area}_alignmentAngle.txt"
        old = angles.read_text() if angles.is_file() else "## Global alignment angle per disjoint space ##\n"
        atomic_write_text(angles, old + f"{room} {int(alignment_angle)}\n")
    return d


def write_2d3ds_frame(frames_root, area: str, room: str, camera: str, index: int, *, image,
                      intrinsics, cam_to_world, depth=None) -> None:
    """Write one 2D-3D-S frame (rgb png, depth png in 1/512 m with 65535 = none, pose json)."""
    base = Path(frames_root) / area / "data"
    stem = f"camera_{camera}_{room}_frame_{index}_domain"
    _save_image(base / "rgb" / f"{stem}_rgb.png", image, "PNG")
    w2c = np.linalg.inv(np.asarray(cam_to_world, dtype=np.float64))
    atomic_write_text(base / "pose" / f"{stem}_pose.json", json.dumps(
        {"camera_k_matrix": np.asarray(intrinsics)[:3, :3].tolist(),
         "camera_rt_matrix": w2c[:3].tolist(), "camera_uuid": camera, "room": room,
         "frame_num": index}))
    if depth is not None:
        raw = np.round(np.asarray(depth, np.float64) * 512.0)
        raw = np.where(np.asarray(depth) > 0, np.minimum(raw, 65534), 65535).astype(np.uint16)
        write_png_uint16(base / "depth" / f"{stem}_depth.png", raw)


def _quat(r: np.ndarray) -> list:
    """Rotation matrix -> unit quaternion [w, x, y, z]."""
    m = np.asarray(r, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0] * 4
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.asarray(q)
    return (q / np.linalg.norm(q)).tolist()


def write_nuscenes_raw(root, version: str, samples) -> None:
    """Write keyframes in the nuScenes v1.0 layout (json tables, sweeps, images, lidarseg).

    Every table the devkit loads is written (``attribute``, ``visibility``, ``instance`` and
    ``sample_annotation`` empty; one ``map`` with a blank mask), with each scene's samples
    linked in timestamp order, so ``nuscenes.NuScenes`` opens the tree.

    Parameters
    ----------
    samples : iterable of dict
        Keys: ``token``, ``scene`` (scene name), ``timestamp`` (int µs), ``lidar_name``,
        ``points`` float32 (N, 5), ``lidarseg`` uint8 (N,) or None, ``lidar2ego`` (4, 4),
        ``ego2global`` (4, 4), ``cams``: {channel: dict(name, image, intrinsics (3, 3),
        cam2ego (4, 4), ego2global (4, 4))}.
    """
    from logosp.data.nuscenes import NUSCENES_CATEGORIES

    root = Path(root)
    tables = {k: [] for k in ("sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose",
                              "scene", "lidarseg", "category", "log", "attribute", "visibility",
                              "instance", "sample_annotation", "map")}
    sensors = {}
    scenes = {}

    def tok(*parts) -> str:
        import hashlib
        return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()

    def sensor(channel, modality):
        if channel not in sensors:
            sensors[channel] = tok("sensor", channel)
            tables["sensor"].append({"token": sensors[channel], "channel": channel,
                                     "modality": modality})
        return sensors[channel]

    def add_sd(sample_tok, channel, modality, filename, calib, ego, ts, k=None):
        cs = tok("cs", sample_tok, channel)
        ep = tok("ep", sample_tok, channel)
        sd = tok("sd", sample_tok, channel)
        tables["calibrated_sensor"].append({
            "token": cs, "sensor_token": sensor(channel, modality),
            "translation": np.asarray(calib)[:3, 3].tolist(), "rotation": _quat(np.asarray(calib)[:3, :3]),
            "camera_intrinsic": [] if k is None else np.asarray(k)[:3, :3].tolist()})
        tables["ego_pose"].append({"token": ep, "timestamp": ts,
                                   "translation": np.asarray(ego)[:3, 3].tolist(),
                                   "rotation": _quat(np.asarray(ego)[:3, :3])})
        tables["sample_data"].append({
            "token": sd, "sample_token": sample_tok, "ego_pose_token": ep,
            "calibrated_sensor_token": cs, "timestamp": ts, "fileformat": "pcd" if k is None else "jpg",
            "is_key_frame": True, "height": 0, "width": 0, "filename": filename,
            "prev": "", "next": ""})
        return sd

    for s in samples:
        sc = s["scene"]
        if sc not in scenes:
            scenes[sc] = tok("scene", sc)
            tables["scene"].append({"token": scenes[sc], "name": sc, "log_token": tok("log"),
                                    "nbr_samples": 0, "first_sample_token": "",
                                    "last_sample_token": "", "description": ""})
        tables["sample"].append({"token": s["token"], "timestamp": s["timestamp"],
                                 "scene_token": scenes[sc], "prev": "", "next": ""})
        lname = f"samples/LIDAR_TOP/{s['lidar_name']}"
        (root / lname).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(root / lname, np.asarray(s["points"], np.float32).tobytes())
        sd = add_sd(s["token"], "LIDAR_TOP", "lidar", lname, s["lidar2ego"], s["ego2global"],
                    s["timestamp"])
        if s.get("lidarseg") is not None:
            fname = f"lidarseg/{version}/{sd}_lidarseg.bin"
            atomic_write_bytes(root / fname, np.asarray(s["lidarseg"], np.uint8).tobytes())
            # As published: a lidarseg record's token is its sample_data token.
            tables["lidarseg"].append({"token": sd, "sample_data_token": sd,
                                       "filename": fname})
        for ch, cam in s["cams"].items():
            cname = f"samples/{ch}/{cam['name']}"
            _save_image(root / cname, cam["image"], "JPEG")
            add_sd(s["token"], ch, "camera", cname, cam["cam2ego"], cam["ego2global"],
                   s["timestamp"], k=cam["intrinsics"])
    tables["category"] = [{"token": tok("cat", n), "name": n, "description": "", "index": i}
                          for i, n in enumerate(NUSCENES_CATEGORIES)]
    tables["log"] = [{"token": tok("log"), "logfile": "", "vehicle": "", "date_captured": "",
                      "location": ""}]
    by_scene = {}
    for rec in tables["sample"]:
        by_scene.setdefault(rec["scene_token"], []).append(rec)
    for sc in tables["scene"]:
        recs = sorted(by_scene.get(sc["token"], []), key=lambda r: r["timestamp"])
        for a, b in zip(recs, recs[1:]):
            a["next"], b["prev"] = b["token"], a["token"]
        sc.update(nbr_samples=len(recs), first_sample_token=recs[0]["token"] if recs else "",
                  last_sample_token=recs[-1]["token"] if recs else "")
    mask = "maps/blank.png"
    _save_image(root / mask, np.zeros((8, 8, 3), np.uint8), "PNG")
    tables["map"] = [{"token": tok("map"), "log_tokens": [tok("log")], "category": "semantic_prior",
                      "filename": mask}]
    for name, rows in tables.items():
        atomic_write_text(root / version / f"{name}.json", json.dumps(rows))


def scannet_sample_to_raw(sample_dir, label_map_file, root, scene_ids, *, n_frames=None,
                          depth_size=(640, 480)) -> list:
    """Write the toolkit-format ScanNet sample as raw-layout scenes named ``scene_ids``.

    The vertices go back to the raw mesh frame with the inverse ``axis_align_matrix`` (and
    ``axisAlignment`` is written to ``<scene>.txt``); every (instance, NYU40) pair becomes a
    segment and an aggregation group; each frame gets a depth map z-buffered from the
    vertices at ``depth_size`` with the colour intrinsics scaled to it (so the depth and
    colour cameras agree exactly). ``n_frames`` repeats the sample's frames cyclically under
    new ids (0, 1, ...) to make scenes of realistic size; default the sample's own frames
    under their own ids. The first scene is written, the others copied with renamed files.

    Returns
    -------
    dirs : list of Path
    """
    import pickle
    import shutil

    from PIL import Image

    from logosp.data.scannet import scale_intrinsics

    sample_dir = Path(sample_dir)
    with open(sample_dir / "scannet_infos.pkl", "rb") as fh:
        info = pickle.load(fh)[0]
    align = np.asarray(info["annos"]["axis_align_matrix"], dtype=np.float64)
    vert = np.load(sample_dir / "vert.npy")
    inv = np.linalg.inv(align)
    raw = (vert[:, :3].astype(np.float64) @ inv[:3, :3].T + inv[:3, 3]).astype(np.float32)
    k_color = np.asarray(info["intrinsics"], dtype=np.float64)[:3, :3]
    images = [np.asarray(Image.open(sample_dir / "color" / Path(p).name).convert("RGB"))
              for p in info["img_paths"]]
    k_depth = scale_intrinsics(k_color, (images[0].shape[1], images[0].shape[0]), depth_size)
    poses = [np.asarray(p, dtype=np.float64) for p in info["extrinsics"]]
    depths = [render_depth(raw, p, k_depth, *depth_size) for p in poses]
    if n_frames is None:
        stems = [str(int(Path(p).stem)) for p in info["img_paths"]]
        order = list(range(len(poses)))
    else:
        stems = [str(i) for i in range(n_frames)]
        order = [i % len(poses) for i in range(n_frames)]
    frames = [(s, images[j], poses[j], depths[j]) for s, j in zip(stems, order)]
    scene_ids = list(scene_ids)
    first = write_scannet_raw_scene(
        root, scene_ids[0], xyz=raw, rgb=np.round(vert[:, 3:6]).astype(np.uint8),
        nyu40=np.load(sample_dir / "sem_label_nyu40.npy"),
        instances=np.load(sample_dir / "ins_label.npy"), label_map_file=label_map_file,
        axis_align=align, frames=frames, intrinsic_color=k_color, intrinsic_depth=k_depth)
    dirs = [first]
    for sid in scene_ids[1:]:
        d = first.parent / sid
        if d.exists():
            shutil.rmtree(d)
        shutil.copytree(first, d)
        for p in list(d.iterdir()):
            if p.is_file() and p.name.startswith(scene_ids[0]):
                p.rename(d / (sid + p.name[len(scene_ids[0]):]))
        dirs.append(d)
    return dirs
