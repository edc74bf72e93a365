"""LogoSP on S3DIS: prepare -> DINOv2 features -> superpoints -> train -> evaluate.

    ray job submit --working-dir . -- python jobs/s3dis.py \
        --root /data/s3dis/Stanford3dDataset_v1.2_Aligned_Version \
        --out /data/runs/s3dis --weights /models/dinov2_vits14_pretrain.pth --device cuda

Layout: Stanford3dDataset_v1.2_Aligned_Version rooms with the 2D-3D-S frames of the
sibling Stanford2d3dDataset_noXYZ (or --option frames_root=DIR); train = areas 1-4, 6,
val = area 5.
``--check`` validates everything and prints the plan without running.
Each stage skips what is already done, so the same command resumes an interrupted job;
another training setting (``--set``) trains in a new ``OUT/runs/<config-hash>/``.
"""

import sys

import _bootstrap  # noqa: F401  (logosp importable from a checkout)

from logosp.cli.run import job_main

if __name__ == "__main__":
    sys.exit(job_main("s3dis", doc=__doc__, prog="jobs/s3dis.py"))
