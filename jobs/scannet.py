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
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _dataset_cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main("scannet", __doc__))
