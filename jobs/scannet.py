"""LogoSP on scannet: prepare -> DINOv2 features -> superpoints -> train -> evaluate.

    ray job submit --working-dir . -- python jobs/scannet.py --root /data/scannet \
        --out /data/runs/scannet --weights /models/dinov2_vits14_pretrain.pth --device cuda

Each stage skips what is already done, so the same command resumes an interrupted job.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _dataset_cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main("scannet", __doc__))
