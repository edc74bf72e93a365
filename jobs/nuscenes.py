"""LogoSP on nuscenes: prepare -> DINOv2 features -> superpoints -> train -> evaluate.

    ray job submit --working-dir . -- python jobs/nuscenes.py --root /data/nuscenes \
        --out /data/runs/nuscenes --weights /models/dinov2_vits14_pretrain.pth --device cuda

Each stage skips what is already done, so the same command resumes an interrupted job.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _dataset_cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main("nuscenes", __doc__))
