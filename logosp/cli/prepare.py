"""``logosp prepare``: read a dataset as its owners publish it into a scene store.

Example::

    logosp prepare scannet --root /data/scannet --out stores/scannet --split train --workers 8
    logosp prepare nuscenes --root /data/nuscenes --format raw --out stores/nuscenes
    logosp prepare scans --root my_scans --out stores/mine --classes 12
    logosp prepare scannet --root /data/scannet --out stores/two --scenes scene0000_00,scene0001_00

Scenes are read by Ray tasks (``--workers`` at once) and written atomically; rerunning the
same command resumes, skipping the scenes already finished. The summary lists scenes,
points, frames, the label histogram and every scene that failed (exit status 1 then).
"""

from __future__ import annotations

import json
import sys

from logosp.cli._common import add_command, comma_list, locate
from logosp.exceptions import ConfigError

__all__ = ["register", "run"]

def _image_size(text: str):
    try:
        w, h = text.lower().split("x")
        return (int(w), int(h))
    except ValueError:
        raise ConfigError(f"--image-size: expected WIDTHxHEIGHT like 320x240, got {text!r}") from None


def register(subparsers) -> None:
    from logosp.data.registry import dataset_names, get_dataset

    p = add_command(subparsers, "prepare", __doc__,
                    help="read a dataset into a scene store (Ray tasks, resumable)")
    names = dataset_names(with_root=True)
    p.add_argument("dataset", choices=names)
    p.add_argument("--root", required=True,
                   help="dataset folder as published, or a bucket prefix (s3://, gs://)")
    p.add_argument("--out", required=True,
                   help="scene store folder (created if missing) or bucket prefix")
    formats = sorted({f for n in names for f in get_dataset(n).formats})
    p.add_argument("--format", choices=formats, default=None,
                   help="input layout (default: detected from --root)")
    p.add_argument("--split", default="all",
                   help="split to read: all, train, val, test; S3DIS also area_N, "
                        "fold_K_{train,val}; nuScenes also mini_train, mini_val; "
                        "SemanticKITTI also a sequence number")
    p.add_argument("--workers", type=int, default=1, help="scenes read at once (Ray tasks)")
    p.add_argument("--no-ray", action="store_true", help="read in this process, no Ray")
    p.add_argument("--address", default=None, help="Ray cluster address (default $RAY_ADDRESS "
                   "or a local instance)")
    p.add_argument("--overwrite", action="store_true",
                   help="rewrite scenes already in the store")
    p.add_argument("--scenes", type=comma_list, default=None, metavar="A,B,...",
                   help="only these scene ids, comma-separated")
    g = p.add_argument_group("reader options (only those the reader takes may be given)")
    g.add_argument("--frame-stride", type=int, default=None,
                   help="keep every Nth frame (ScanNet raw: ids multiple of N, default 20; "
                        "S3DIS: default 5; toolkit: default 1)")
    g.add_argument("--image-size", type=_image_size, default=None,
                   help="resize frames to WIDTHxHEIGHT, scaling intrinsics")
    g.add_argument("--no-frames", action="store_true", help="do not read posed frames")
    g.add_argument("--max-distance", type=float, default=None,
                   help="label points beyond this many metres -1 (nuScenes default 50)")
    g.add_argument("--frames-root", default=None,
                   help="where frames live (ScanNet .sens exports, S3DIS 2D-3D-S folder)")
    g.add_argument("--version", dest="nusc_version", default=None,
                   help="nuScenes table version, e.g. v1.0-mini")
    g.add_argument("--classes", dest="num_classes", type=int, default=None,
                   help="your own scans: the number of classes (labels files are checked "
                        "against it)")
    p.add_argument("--json", default=None, help="also write the summary as JSON here")
    p.set_defaults(func=run)


def _options(args, accepted) -> dict:
    given = {
        "frame_stride": args.frame_stride,
        "image_size": args.image_size,
        "load_frames": False if args.no_frames else None,
        "max_distance": args.max_distance,
        "frames_root": args.frames_root,
        "version": args.nusc_version,
        "num_classes": args.num_classes,
    }
    flags = {"frame_stride": "--frame-stride", "image_size": "--image-size",
             "load_frames": "--no-frames", "max_distance": "--max-distance",
             "frames_root": "--frames-root", "version": "--version",
             "num_classes": "--classes"}
    opts = {}
    for k, v in given.items():
        if v is None:
            continue
        if k not in accepted:
            raise ConfigError(f"{flags[k]}: does not apply to this reader (it takes "
                              f"{[flags.get(a, a) for a in accepted if a in flags]})")
        opts[k] = v
    return opts


def _print_summary(s: dict, out) -> None:
    print(f"logosp prepare {s['dataset']} ({s['format']}, split {s['split']}) -> {s['store']}",
          file=out)
    print(f"  scenes: {s['n_scenes']} ({s['n_written']} written, {s['n_skipped']} already "
          f"there, {s['n_failed']} failed) in {s['seconds']:.1f} s", file=out)
    print(f"  points: {s['n_points']}  frames: {s['n_frames']}", file=out)
    hist = s["label_histogram"]
    total = sum(hist.values())
    if total:
        print("  labels:", file=out)
        width = max(len(k) for k in hist)
        for name, count in hist.items():
            print(f"    {name:<{width}} {count:>12d}  {100.0 * count / total:5.1f} %", file=out)
    else:
        print("  labels: none (unlabelled scenes)", file=out)
    if s["failed"]:
        print("  failed scenes:", file=out)
        for f in s["failed"]:
            print(f"    {f['scene']}: {f['error']}", file=out)


def run(args) -> int:
    from logosp.data.readers import detect_format, get_reader, reader_options
    from logosp.distributed.prepare import prepare_dataset

    locate(args, "root", "out", "frames_root", "json", must_exist=("root", "frames_root"))
    fmt = args.format or detect_format(args.dataset, args.root)
    opts = _options(args, reader_options(args.dataset, fmt))
    reader = get_reader(args.dataset, args.root, fmt, **opts)
    summary = prepare_dataset(reader, args.out, split=args.split, num_workers=args.workers,
                              use_ray=not args.no_ray, overwrite=args.overwrite,
                              scene_ids=args.scenes, address=args.address)
    _print_summary(summary, sys.stdout)
    if args.json:
        from logosp.utils.atomic import atomic_write_text

        atomic_write_text(args.json, json.dumps(summary, indent=1))
    return 1 if summary["n_failed"] else 0
