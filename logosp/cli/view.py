"""``logosp view``: one self-contained HTML page of a scene, to open in a browser from disk.

Examples::

    logosp view out/demo --out room.html                 # a run: its first held-out room
    logosp view out/demo --scene room_0003 --out r3.html # a training room of that run
    logosp view stores/scannet --scene scene0011_00 --out s.html --checkpoint out/runs/HASH/checkpoint.pt
    logosp view stores/scannet/scenes/scene0011_00 --out s.html   # the store's own arrays
    logosp view pred/scene0011_00.npy --cloud stores/scannet --out s.html
    logosp view pred/scene0011_00.ply --out s.html       # a label PLY carries its points
    logosp view s3://bucket/runs/demo --out room.html    # a run in a bucket (AWS_* variables)

The page (its own WebGL 2 point renderer inlined; it loads nothing from the network) draws
the points as GL points and colours them by RGB, prediction, ground truth, superpoints or a global pattern (each
superpoint's value in one eigenvector of the superpoint graph). Orbit, pan and zoom with the
mouse; a legend with each class's IoU; clicking a point shows its class, superpoint and
coordinates. ``--budget`` points are drawn (by default every embedded point; a slider
changes it, and fewer are drawn while the view moves) out of at most ``--max-points``
embedded (larger scenes: a uniform random sample, which the page states).
"""

from __future__ import annotations

import sys
import time

from logosp.cli._common import add_command, add_device_argument, locate, location

__all__ = ["register", "run"]


def register(subparsers) -> None:
    from logosp.viewer import DEFAULT_BUDGET, DEFAULT_MAX_POINTS

    p = add_command(subparsers, "view", __doc__,
                    help="an interactive HTML page of a scene (prediction, superpoints, "
                         "patterns)")
    p.add_argument("source", metavar="SOURCE",
                   help="a run's output folder, a scene store (or STORE/scenes/NAME), or a "
                        "prediction .ply/.npy; a local path or a bucket URI (s3://, gs://)")
    p.add_argument("--out", required=True, metavar="PAGE.html",
                   help="the page to write (a file or an object in a bucket)")
    p.add_argument("--scene", default=None,
                   help="scene name (default: a run's first held-out scene, a store's first "
                        "scene, a prediction file's stem)")
    p.add_argument("--cloud", default=None, metavar="STORE|CLOUD.ply",
                   help="the points of a prediction file (a store or a .ply)")
    p.add_argument("--checkpoint", default=None, metavar="CKPT",
                   help="a trained checkpoint: predict the scene, grow its superpoints and "
                        "build the pattern graph with this network (default for a job's "
                        "output: the run its metrics.json names, OUT/runs/<hash>/)")
    p.add_argument("--no-network", action="store_true",
                   help="use only the arrays on disk, never a run's checkpoint")
    p.add_argument("--no-patterns", action="store_true",
                   help="skip the global-patterns mode (no grouper fit)")
    p.add_argument("--patterns", type=int, default=12, metavar="N",
                   help="strongest patterns offered on the page (default 12)")
    p.add_argument("--graph-scenes", type=int, default=50, metavar="N",
                   help="training scenes whose superpoints make the pattern graph (a seeded "
                        "random subset above N; default 50)")
    p.add_argument("--budget", type=int, default=DEFAULT_BUDGET, metavar="N",
                   help=f"points drawn when the page opens (default {DEFAULT_BUDGET:,})")
    p.add_argument("--max-points", type=int, default=DEFAULT_MAX_POINTS, metavar="N",
                   help=f"points embedded in the page (default {DEFAULT_MAX_POINTS:,}; "
                        "larger scenes: a uniform random sample)")
    p.add_argument("--point-size", type=float, default=2.0, metavar="PX",
                   help="initial point size in pixels (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seeds the point order and sample")
    add_device_argument(p)
    p.set_defaults(func=run)


def network(checkpoint, device: str = "auto"):
    """``(features_fn, centroids, cfg, grouper_method)`` of a trained checkpoint on
    ``device`` (``auto``: CUDA when available, else cpu)."""
    import torch

    from logosp.evaluation import load_trained
    from logosp.models.network import point_features

    model, centroids, cfg, _, info = load_trained(checkpoint, require_centroids=False,
                                                  device=device, return_info=True)
    method = info.get("grouper")

    def features_fn(xyz, rgb):
        with torch.no_grad():
            return point_features(model, xyz, rgb, voxel_size=cfg.network.voxel_size,
                                  input_mode=cfg.network.input)

    return features_fn, centroids, cfg, method


def run(args) -> int:
    from logosp.exceptions import InputError
    from logosp.grouping import make_grouper
    from logosp.utils.device import resolve_device
    from logosp.viewer import write_view
    from logosp.viewer.sources import find_run, load_view, training_run

    t0 = time.perf_counter()
    for name in ("budget", "max_points", "patterns", "graph_scenes"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(args, name)}")
    from logosp.utils.fs import as_path

    args.source = location(args.source, "SOURCE", must_exist=True)
    locate(args, "cloud", "checkpoint", "out", must_exist=("cloud", "checkpoint"))
    src = as_path(args.source)
    ck = args.checkpoint
    if ck is None and not args.no_network and not src.is_file():
        run_dir = find_run(src)
        folder = training_run(run_dir) if run_dir is not None else None
        if folder is not None:
            ck = folder / "checkpoint.pt"
    kw = {}
    if ck is not None and not args.no_network:
        if not as_path(ck).is_file():
            raise InputError(f"--checkpoint {ck}: no such file")
        features_fn, centroids, cfg, method = network(ck, resolve_device(args.device))
        kw = dict(features_fn=features_fn, centroids=centroids, cfg=cfg)
        if method in ("sparse", "dense"):
            kw["make_grouper"] = lambda n: make_grouper(method, cfg.grouper)
    view = load_view(src, scene=args.scene, cloud=args.cloud, patterns=not args.no_patterns,
                     n_patterns=args.patterns, graph_scenes=args.graph_scenes, seed=args.seed,
                     **kw)
    out = write_view(args.out, view, budget=args.budget, max_points=args.max_points,
                     seed=args.seed, point_size=args.point_size)
    size = out.stat().st_size / 2 ** 20
    print(f"logosp view: wrote {out} ({view.name}: {view.n_points:,} points, modes "
          f"{', '.join(view.modes)}; {size:.1f} MiB) in {time.perf_counter() - t0:.1f} s; "
          "open it in a browser", file=sys.stdout)
    return 0
