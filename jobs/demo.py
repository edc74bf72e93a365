"""The embedded demo, end to end and offline: procedural rooms -> projected 2D features ->
superpoints -> distillation -> segmentation rounds (growing + grouping in the
graph-frequency domain) -> evaluation.

    python jobs/demo.py --out out/demo [--scenes 20] [--seed 0] [--grouper sparse]
    ray job submit --working-dir . -- python jobs/demo.py --out /tmp/demo --workers 2 \
        --train-workers 2

The same job is ``logosp run demo``. Writes OUT/metrics.json (the held-out rooms, the last
pseudo-labels and the baselines), OUT/view.html and PLY files of one held-out room; a
rerun resumes.
"""

import sys

import _bootstrap  # noqa: F401  (logosp importable from a checkout)

from logosp.cli.run import job_main

if __name__ == "__main__":
    sys.exit(job_main("demo", doc=__doc__, prog="jobs/demo.py"))
