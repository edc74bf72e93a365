"""The paper's ablations (Table "ablative", ScanNet val) as switches on the embedded demo.

Each variant is a config switch of the same demo run, not a code edit: no distillation, no
growing, M^T / M^1, S', and K-means instead of the frequency-domain grouping (GrowSP-style).
Prints one JSON line per variant (held-out mIoU of the trained network, pseudo-label mIoU on
the training rooms) next to the paper's ScanNet number for the same switch, then a summary
line with the rank correlation of the two orderings.

    python benchmarks/ablations.py [--scenes 12] [--out /tmp/ablations] [--quick]
                                   [--variants full,no_growing,...]

``--variants`` runs a subset (e.g. two halves in two processes with two ``--out`` folders);
the summary's rank correlation then covers only those variants.

``--quick`` shrinks rooms and epochs so that the whole table runs in minutes (for checking
the plumbing, not the numbers).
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

#: (name, run_demo keyword arguments, config overrides, paper mIoU on ScanNet val)
VARIANTS = [
    ("full", {}, [], 35.8),
    ("no_distillation", {"distill": False}, [], 26.8),
    ("no_growing", {}, ["growing.grow=false"], 29.3),
    ("m_last_small", {}, ["growing.m_last=M_LAST_SMALL"], 32.4),
    ("m_first_small", {}, ["growing.m_first=M_FIRST_SMALL"], 32.1),
    ("kmeans_grouping", {"grouper": "kmeans"}, [], 31.4),
    ("n_groups_small", {}, ["grouper.n_groups=N_GROUPS_SMALL"], 32.4),
]


def _spearman(a, b) -> float:
    import numpy as np
    from scipy.stats import spearmanr

    return float(spearmanr(np.asarray(a), np.asarray(b)).statistic)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--out", default="/tmp/logosp_ablations")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    names = [v[0] for v in VARIANTS]
    ap.add_argument("--variants", default=",".join(names),
                    help=f"comma-separated subset of: {', '.join(names)}")
    args = ap.parse_args(argv)
    chosen = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = sorted(set(chosen) - set(names))
    if unknown or not chosen:
        ap.error(f"--variants: unknown {unknown}; choose from {names}")
    base = {"n_scenes": args.scenes, "seed": args.seed, "verbose": False}
    common = []
    if args.quick:
        base.update(QUICK_DEMO)
        common = list(QUICK_OVERRIDES)
    out = Path(args.out)
    m_first, m_last = 40, 20
    # The paper's S' = 30 against its default 50: about 60 % of the default.
    n_groups = 12 if args.quick else 30
    subst = {"N_GROUPS_SMALL": str(max(2, round(0.6 * n_groups))),
             "M_LAST_SMALL": str(m_last // 2),
             "M_FIRST_SMALL": str((m_first + m_last) // 2)}
    rows = []
    store_src = None
    for name, kwargs, overrides, paper in VARIANTS:
        if name not in chosen:
            continue
        run_out = out / name
        if store_src is not None and not (run_out / "store").exists():
            # Rooms, features and superpoints are shared: only training differs.
            shutil.copytree(store_src, run_out / "store")
        ov = common + [o.split("=")[0] + "=" + subst.get(o.split("=")[1], o.split("=")[1])
                       for o in overrides]
        m = run_demo(run_out, overrides=ov, **base, **kwargs)
        store_src = store_src or run_out / "store"
        row = {"case": name, "overrides": ov, **{k: v for k, v in kwargs.items()},
               "mIoU": round(m["mIoU"], 4), "pseudo_mIoU": round(m["pseudo_labels"]["mIoU"], 4),
               "paper_scannet_mIoU": paper, "seconds": m["seconds"]}
        rows.append(row)
        print(json.dumps(row), flush=True)
    rho = (round(_spearman([r["mIoU"] for r in rows],
                           [r["paper_scannet_mIoU"] for r in rows]), 3)
           if len(rows) >= 3 else None)
    print(json.dumps({"case": "summary", "spearman_vs_paper": rho, "n_variants": len(rows)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
