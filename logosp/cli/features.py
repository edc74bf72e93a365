"""``logosp features``: project DINOv2 features onto every scene of a store.

Example::

    logosp features scannet --store stores/scannet --weights ~/dinov2_vits14_pretrain.pth \\
        --device cuda --workers 2
    logosp features demo --store stores/demo --encoder handcrafted --scenes room_0,room_1

One Ray task per scene (``--workers`` at once) runs the frames through the encoder and
projects the maps onto the points; features are stored as float16 with the settings that
made them, so rerunning the same command resumes, and a run with other weights or settings
recomputes. ``--device auto`` (the default) is CUDA when the Ray cluster (with ``--no-ray``:
this machine) has a GPU, else the CPU. Without ``--weights`` the command refuses, unless
the weight-free stand-in is asked for explicitly with ``--encoder handcrafted`` (it is not
DINOv2).
"""

from __future__ import annotations

import json
import sys

from logosp.cli._common import add_command, add_device_argument, comma_list, locate
from logosp.exceptions import ConfigError

__all__ = ["register", "run"]


def _size(text: str):
    try:
        w, h = text.lower().split("x")
        return (int(h), int(w))
    except ValueError:
        raise ConfigError(f"--input-size: expected WIDTHxHEIGHT like 1274x952, got {text!r}") from None


def _depth_ratio(text: str):
    if text.lower() == "none":
        return None
    if text == "dataset":  # the default: the dataset's setting
        return text
    try:
        return float(text)
    except ValueError:
        raise ConfigError(f"--depth-ratio: expected a number or 'none', got {text!r}") from None


def register(subparsers) -> None:
    from logosp.data.registry import dataset_names
    from logosp.features.extract import ENCODERS

    p = add_command(subparsers, "features", __doc__,
                    help="project DINOv2 features onto the scenes of a store (Ray, resumable)")
    p.add_argument("dataset", choices=dataset_names(),
                   help="sets the network input size, border and depth test")
    p.add_argument("--store", required=True,
                   help="scene store (from `logosp prepare`): a folder or bucket prefix")
    p.add_argument("--weights", default=None,
                   help="DINOv2 checkpoint: official .pth, Hugging Face folder/file, or 'hub' "
                        "for $TORCH_HOME/hub/checkpoints (never downloaded)")
    p.add_argument("--encoder", choices=ENCODERS, default="dinov2",
                   help="'handcrafted' is a weight-free stand-in, not DINOv2")
    p.add_argument("--arch", default="vits14",
                   help="DINOv2 architecture (vits14, vitb14, vitl14, vitg14, *_reg4) or "
                        "'auto' to read it from the checkpoint")
    add_device_argument(p, "the encoder and the projection")
    p.add_argument("--half", action="store_true", help="float16 autocast on CUDA")
    p.add_argument("--workers", type=int, default=1, help="scenes at once (Ray tasks)")
    p.add_argument("--gpus-per-task", type=float, default=None,
                   help="Ray GPUs per task (default 1/workers with --device cuda)")
    p.add_argument("--no-ray", action="store_true", help="run in this process, no Ray")
    p.add_argument("--scenes", type=comma_list, default=None, metavar="A,B,...",
                   help="only these scenes, comma-separated")
    p.add_argument("--overwrite", action="store_true", help="recompute finished scenes")
    g = p.add_argument_group("projection (defaults: the dataset's settings)")
    g.add_argument("--input-size", type=_size, default=None, metavar="WxH",
                   help="network input, multiples of 14 (scannet 1274x952, s3dis 1078x1078, "
                        "nuscenes 798x448)")
    g.add_argument("--border", type=int, default=None, help="pixels ignored at image edges")
    g.add_argument("--depth-ratio", type=_depth_ratio, default="dataset",
                   help="depth test tolerance, or 'none'")
    g.add_argument("--mode", choices=("bilinear", "nearest", "bicubic"), default="bilinear",
                   help="feature lookup: bilinear on the patch grid (default) or the "
                        "authors' bicubic upsampling to the frame")
    g.add_argument("--frame-stride", type=int, default=1, help="use every Nth frame")
    g.add_argument("--batch-size", type=int, default=8, help="frames per encoder batch")
    p.add_argument("--frameless", choices=("no_target", "points", "auto"), default=None,
                   help="scenes without frames (your own scans): no distillation target, or "
                        "point colour+normal descriptors for training without distillation; "
                        "auto: no_target when some scene has frames, else points (default: "
                        "such a scene fails)")
    p.add_argument("--json", default=None, help="also write the summary as JSON here")
    p.set_defaults(func=run)


def _run_frameless(args) -> tuple:
    """Split off the scenes without frames and give them their arrays (``--frameless``).

    Returns ``(scenes with frames, {scene: error} of the frameless ones that failed)``."""
    from logosp.data.store import SceneStore
    from logosp.distributed.frameless import store_frameless_features

    store = SceneStore(args.store, create=False)
    names = args.scenes or store.names()
    bare = [n for n in names if store.has(n) and not store.info(n)["n_frames"]]
    framed = [n for n in names if n not in bare]
    mode = args.frameless if args.frameless != "auto" else ("no_target" if framed else "points")
    res = store_frameless_features(store, bare, mode=mode, num_workers=max(args.workers, 1),
                                   use_ray=not args.no_ray, overwrite=args.overwrite)
    print(f"features: {len(bare)} scenes without frames ({mode})")
    return framed, {r.item: r.error for r in res if not r.ok}


def _device(args) -> str:
    """``--device`` with ``auto`` resolved where the encoder will run (on the Ray cluster's
    workers, or here with ``--no-ray``)."""
    from logosp.distributed.scenes import task_device

    return task_device(args.device, use_ray=not args.no_ray)


def run(args) -> int:
    from logosp.distributed.features import extract_store_features

    locate(args, "store", "json", must_exist=("store",))
    if args.weights is not None and args.weights != "hub":
        locate(args, "weights", must_exist=("weights",))
    bare_failed = {}
    if args.frameless:
        args.scenes, bare_failed = _run_frameless(args)
        for name, err in bare_failed.items():
            print(f"  FAILED {name}: {err}", file=sys.stderr)
        if not args.scenes:
            return 1 if bare_failed else 0
    if args.encoder == "dinov2" and args.weights is None:
        raise ConfigError("no --weights given: pass a DINOv2 checkpoint (a .pth file, a Hugging "
                          "Face folder, or 'hub' for the torch hub cache; nothing is "
                          "downloaded), or ask for the weight-free stand-in explicitly with "
                          "--encoder handcrafted")
    if args.encoder == "handcrafted" and args.weights is not None:
        raise ConfigError("--weights is for the DINOv2 encoder; drop it with --encoder "
                          "handcrafted")
    if args.workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {args.workers}")
    args.device = _device(args)  # after the checks: resolving may start Ray
    summary = extract_store_features(
        args.store, encoder=args.encoder, weights=args.weights,
        arch=None if args.arch == "auto" else args.arch, dataset=args.dataset,
        input_size=args.input_size, border=args.border, depth_ratio=args.depth_ratio,
        mode=args.mode, frame_stride=args.frame_stride, batch_size=args.batch_size,
        device=args.device, half=args.half, names=args.scenes, num_workers=args.workers,
        use_ray=not args.no_ray, overwrite=args.overwrite,
        num_gpus_per_task=args.gpus_per_task)
    meta = summary.meta
    n, seen = summary.n_points, summary.n_with_view
    share = f" ({seen / n:.1%})" if n else ""
    sha = meta.get("weights_sha256") or ""
    print(f"features: {len(summary.computed) + len(summary.skipped)} scenes done "
          f"({len(summary.computed)} computed, {len(summary.skipped)} already done), "
          f"{len(summary.failed)} failed")
    print(f"  encoder {meta.get('encoder')}" + (f" (weights sha256 {sha[:12]})" if sha else "")
          + f", input {meta.get('input_size') or 'frame size'}, projection "
          f"{json.dumps(meta['projection'], sort_keys=True)}")
    print(f"  points: {seen} with a view{share}, {summary.n_without_view} without (no target)")
    if summary.no_frames:
        print(f"  warning: {len(summary.no_frames)} scene(s) have no frames (all poses invalid); "
              f"their points have no feature: {', '.join(summary.no_frames[:5])}",
              file=sys.stderr)
    for name, err in summary.failed:
        print(f"  FAILED {name}: {err}", file=sys.stderr)
    if args.json:
        from logosp.utils.atomic import atomic_write_text

        atomic_write_text(args.json, json.dumps(summary.to_dict(), indent=1, sort_keys=True))
    return 1 if summary.failed or bare_failed else 0
