"""LogoSP on your own scans: a folder of point clouds (and posed RGB-D frames) in, segmented
clouds out (``logosp run scans``).

    ray job submit --working-dir . -- python jobs/scans.py --root /data/my_scans \
        --out /data/runs/my_scans --classes 12 --weights /models/dinov2_vits14_pretrain.pth

``--root`` holds ``<scan>.ply|.pcd|.las|.laz|.npy`` files, optionally ``<scan>/`` folders of
posed frames (``color/``, ``depth/``, ``trajectory.log``, ``intrinsic.json``, Open3D's
conventions) and ``<scan>.labels.npy`` files (evaluation only). ``--weights`` is needed only
when scans have frames. Writes ``OUT/pred/<scan>.ply`` and ``.npy``, ``OUT/metrics.json`` and
``OUT/failures.json``; each stage skips what is done, so the same command resumes.

With a trained network, a new folder is segmented without training (no ``--classes`` or
``--weights`` needed; ``--matching`` writes class ids instead of cluster ids)::

    ray job submit --working-dir . -- python jobs/scans.py --root /data/new_scans \
        --out /data/runs/new --checkpoint /data/runs/my_scans/runs/<hash>/checkpoint.pt \
        --matching /data/runs/my_scans/matching.json

Exit status 1 when more scans failed than ``--max-failed`` allows, 2 on a bad argument.
"""

import sys

import _bootstrap  # noqa: F401  (logosp importable from a checkout)

from logosp.cli.run import job_main

if __name__ == "__main__":
    sys.exit(job_main("scans", doc=__doc__, prog="jobs/scans.py"))
