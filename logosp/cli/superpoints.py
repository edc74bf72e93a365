"""``logosp superpoints``: initial superpoints of every scene of a store, as Ray tasks.

Example::

    logosp superpoints --store stores/scannet --dataset scannet --workers 8
    logosp superpoints --store stores/nuscenes --method ransac_euclidean --voxel-size 0.15
    logosp superpoints --store stores/demo --param seed_resolution=8 --param n_refine_iterations=2
    logosp superpoints --store stores/scannet --dataset scannet --param seed_resolution=5 \\
        --param n_refine_iterations=2 --param color_threshold=15 --param n_superpoints=600

Ids go into each scene's ``superpoints`` array with the settings as meta; rerunning the same
command skips the scenes already done. The report gives superpoint counts, coverage, purity
against the labels (when the scenes have them) and every scene that failed (exit status 1).
"""

from __future__ import annotations

import json
import sys
import time

from logosp.cli._common import add_command, comma_list, locate
from logosp.exceptions import ConfigError

__all__ = ["register", "run"]

def _preset_settings(dataset: str) -> tuple:
    """(method, voxel size in m, method parameters) of the dataset's ``-authors_code`` preset
    (its ``-paper`` one where the authors published no script): the config presets are the
    one source."""
    from logosp.config import PRESETS, get_preset

    name = f"{dataset}-authors_code"
    sp = get_preset(name if name in PRESETS else f"{dataset}-paper").superpoints.params()
    return sp.pop("method"), sp.pop("voxel_size"), {k: v for k, v in sp.items()
                                                    if k != "min_points"}


def _param(text: str):
    if "=" not in text:
        raise ConfigError(f"--param: expected NAME=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value  # a bare string such as distance=paper
    return key.strip(), parsed


def register(subparsers) -> None:
    from logosp.data.registry import dataset_names

    p = add_command(subparsers, "superpoints", __doc__,
                    help="initial superpoints of every scene of a store (Ray tasks)")
    p.add_argument("--store", required=True, help="scene store folder or bucket prefix")
    p.add_argument("--dataset", choices=dataset_names(with_classes=True), default=None,
                   help="start from the authors' settings for this dataset")
    p.add_argument("--method", default=None,
                   choices=("vccs_region_growing", "felzenszwalb", "ransac_euclidean"),
                   help="segmentation method (default: the dataset's, else "
                        "vccs_region_growing)")
    p.add_argument("--voxel-size", type=float, default=None,
                   help="voxel edge in metres (default: the dataset's, else 0.05)")
    p.add_argument("--param", type=_param, action="append", default=[],
                   metavar="NAME=VALUE", help="a method parameter (repeatable), e.g. "
                   "seed_resolution=8")
    p.add_argument("--min-points", type=int, default=10,
                   help="drop superpoints with fewer points (default 10)")
    p.add_argument("--seed", type=int, default=0, help="dataset seed (RANSAC)")
    p.add_argument("--scenes", type=comma_list, default=None, metavar="A,B,...",
                   help="only these scenes, comma-separated")
    p.add_argument("--workers", type=int, default=1, help="scenes processed at once")
    p.add_argument("--no-ray", action="store_true", help="run in this process, no Ray")
    p.add_argument("--address", default=None, help="Ray cluster address (default "
                   "$RAY_ADDRESS or a local instance)")
    p.add_argument("--overwrite", action="store_true", help="recompute finished scenes")
    p.add_argument("--json", default=None, help="also write the report as JSON here")
    p.set_defaults(func=run)


def _settings(args):
    method, voxel, params = "vccs_region_growing", 0.05, {}
    if args.dataset:
        method, voxel, params = _preset_settings(args.dataset)
    if args.method and args.method != method:
        if args.dataset:
            params = {}  # the preset's parameters belong to its own method
        method = args.method
    if args.voxel_size is not None:
        if args.voxel_size <= 0:
            raise ConfigError(f"--voxel-size: must be > 0, got {args.voxel_size}")
        voxel = args.voxel_size
    params.update(dict(args.param))
    if args.workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {args.workers}")
    if args.min_points < 1:
        raise ConfigError(f"--min-points: must be >= 1, got {args.min_points}")
    return method, voxel, params


def summarize(results, *, method, voxel_size, params, seconds, store) -> dict:
    """The report of a run from its task results."""
    done = [r.value for r in results if r.ok and not r.value["skipped"]]
    skipped = [r.value["scene"] for r in results if r.ok and r.value["skipped"]]
    failed = [{"scene": str(r.item), "error": r.error} for r in results if not r.ok]
    counts = [d["n_superpoints"] for d in done]
    purities = [d["purity"] for d in done if "purity" in d and d["purity"] == d["purity"]]
    pts = sum(d["n_points"] for d in done)
    covered = sum(d["coverage"] * d["n_points"] for d in done)
    return {
        "store": str(store), "method": method, "voxel_size": voxel_size, "params": params,
        "n_scenes": len(results), "n_computed": len(done), "n_skipped": len(skipped),
        "n_failed": len(failed), "failed": failed, "seconds": seconds,
        "superpoints_per_scene": {
            "mean": sum(counts) / len(counts) if counts else None,
            "min": min(counts) if counts else None, "max": max(counts) if counts else None},
        "coverage": covered / pts if pts else None,
        "purity_mean": sum(purities) / len(purities) if purities else None,
        "compute_seconds": sum(d["seconds"] for d in done),
    }


def _print(s: dict, out) -> None:
    print(f"logosp superpoints {s['method']} (voxel {s['voxel_size']} m) -> {s['store']}",
          file=out)
    print(f"  scenes: {s['n_scenes']} ({s['n_computed']} computed, {s['n_skipped']} already "
          f"done, {s['n_failed']} failed) in {s['seconds']:.1f} s "
          f"({s['compute_seconds']:.1f} s computing)", file=out)
    sp = s["superpoints_per_scene"]
    if sp["mean"] is not None:
        print(f"  superpoints per scene: mean {sp['mean']:.1f}, min {sp['min']}, "
              f"max {sp['max']}; coverage {100 * s['coverage']:.2f} %", file=out)
    if s["purity_mean"] is not None:
        print(f"  purity (mean over labelled scenes): {s['purity_mean']:.4f}", file=out)
    for f in s["failed"]:
        print(f"  failed: {f['scene']}: {f['error']}", file=out)


def run(args) -> int:
    from logosp.data.store import SceneStore
    from logosp.distributed.superpoints import build_superpoints

    method, voxel, params = _settings(args)
    locate(args, "store", "json", must_exist=("store",))
    store = SceneStore(args.store, create=False)
    if not args.no_ray:
        from logosp.distributed.scenes import init_ray

        init_ray(address=args.address)
    t0 = time.perf_counter()
    settings = {"method": method, "voxel_size": voxel, "min_points": args.min_points, **params}
    results = build_superpoints(store, settings, seed=args.seed, names=args.scenes,
                                num_workers=args.workers, use_ray=not args.no_ray,
                                overwrite=args.overwrite)
    summary = summarize(results, method=method, voxel_size=voxel, params=params,
                        seconds=time.perf_counter() - t0, store=store.path)
    _print(summary, sys.stdout)
    if args.json:
        from logosp.utils.atomic import atomic_write_text

        atomic_write_text(args.json, json.dumps(summary, indent=1))
    return 1 if summary["n_failed"] else 0
