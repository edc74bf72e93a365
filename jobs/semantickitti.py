"""LogoSP on SemanticKITTI: prepare -> DINOv2 features -> superpoints -> train -> evaluate.

    ray job submit --working-dir . -- python jobs/semantickitti.py --root /data/semantickitti \
        --out /data/runs/semantickitti --weights /models/dinov2_vits14_pretrain.pth --device cuda

Layout: sequences/NN/velodyne/*.bin + labels/*.label (or the .npy export), with
image_2/ + calib.txt for colour and DINOv2 features where present (without images the
network trains without distillation); sequences 00-07, 09-10 train, 08 val.
``--check`` validates everything and prints the plan without running.
Each stage skips what is already done, so the same command resumes an interrupted job;
another training setting (``--set``) trains in a new ``OUT/runs/<config-hash>/``.
"""

import sys

import _bootstrap  # noqa: F401  (logosp importable from a checkout)

from logosp.cli.run import job_main

if __name__ == "__main__":
    sys.exit(job_main("semantickitti", doc=__doc__, prog="jobs/semantickitti.py"))
