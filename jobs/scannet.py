"""LogoSP on ScanNet v2: prepare -> DINOv2 features -> superpoints -> train -> evaluate.

    ray job submit --working-dir . -- python jobs/scannet.py --root /data/scannet \
        --out /data/runs/scannet --weights /models/dinov2_vits14_pretrain.pth --device cuda

Layout: the raw release (scans/<scene>/...) or the detection toolkit's export;
splits from scannetv2_<split>.txt.
``--check`` validates everything and prints the plan without running.
Each stage skips what is already done, so the same command resumes an interrupted job;
another training setting (``--set``) trains in a new ``OUT/runs/<config-hash>/``.
"""

import sys

import _bootstrap  # noqa: F401  (logosp importable from a checkout)

from logosp.cli.run import job_main

if __name__ == "__main__":
    sys.exit(job_main("scannet", doc=__doc__, prog="jobs/scannet.py"))
