"""LogoSP on nuScenes: prepare -> DINOv2 features -> superpoints -> train -> evaluate.

    ray job submit --working-dir . -- python jobs/nuscenes.py --root /data/nuscenes \
        --out /data/runs/nuscenes --weights /models/dinov2_vits14_pretrain.pth --device cuda

Layout: the v1.0 release (v1.0-*/ tables, samples/, lidarseg/) or the toolkit's info
pickles; v1.0-mini trains on mini_train and evaluates on mini_val, v1.0-trainval on the
official 700/150 scenes (shipped, no devkit needed); --version picks one of several.
``--check`` validates everything and prints the plan without running.
Each stage skips what is already done, so the same command resumes an interrupted job;
another training setting (``--set``) trains in a new ``OUT/runs/<config-hash>/``.
"""

import sys

import _bootstrap  # noqa: F401  (logosp importable from a checkout)

from logosp.cli.run import job_main

if __name__ == "__main__":
    sys.exit(job_main("nuscenes", doc=__doc__, prog="jobs/nuscenes.py"))
