"""Ray Train with 1 vs 2 workers on the demo: metrics and time, measured in one run.

The same rooms, features and superpoints (built once), the same seed and config; only the
Ray Train worker count differs (the global batch is split over the workers). Prints one JSON
line per worker count and a summary with the mIoU differences (expected: within run-to-run
noise, since DDP changes the batch composition and the float summation order).

    python benchmarks/train_workers.py [--scenes 8] [--out /tmp/train_workers]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _quick import QUICK_DEMO, QUICK_OVERRIDES  # noqa: E402  (this folder)

from logosp.pipeline.demo import run_demo  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--out", default="/tmp/logosp_train_workers")
    ap.add_argument("--quick", action="store_true", help="small rooms, few epochs")
    args = ap.parse_args(argv)
    kw = {"n_scenes": args.scenes, "verbose": False}
    ov = []
    if args.quick:
        kw.update(QUICK_DEMO)
        ov = list(QUICK_OVERRIDES)
    out = Path(args.out)
    rows = {}
    for workers in (1, 2):
        run_out = out / f"w{workers}"
        if workers == 2 and not (run_out / "store").exists():
            shutil.copytree(out / "w1" / "store", run_out / "store")
        m = run_demo(run_out, workers=workers, overrides=ov, **kw)
        rows[workers] = m
        print(json.dumps({"case": f"ray_train_{workers}_workers", "workers": workers,
                          "mIoU": round(m["mIoU"], 4), "OA": round(m["OA"], 4),
                          "pseudo_mIoU": round(m["pseudo_labels"]["mIoU"], 4),
                          "training_s": m["stages"]["train"]["seconds"]}), flush=True)
    print(json.dumps({"case": "summary",
                      "mIoU_diff": round(rows[2]["mIoU"] - rows[1]["mIoU"], 4),
                      "pseudo_mIoU_diff": round(rows[2]["pseudo_labels"]["mIoU"]
                                                - rows[1]["pseudo_labels"]["mIoU"], 4),
                      "training_time_ratio_1_over_2": round(
                          rows[1]["stages"]["train"]["seconds"] / rows[2]["stages"]["train"]["seconds"], 3)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
