"""The embedded demo: the job runner on procedurally generated rooms, offline.

The demo is the ``demo`` dataset of the registry (:class:`logosp.data.synthetic.
SyntheticReader`: rooms with rendered RGB-D frames, generated on read) run by
:func:`logosp.pipeline.runner.run_job` with :data:`DEMO_DEFAULTS`: no Ray unless asked, the
weight-free descriptor encoder unless DINOv2 weights are given, half the authors' network
widths, the baselines (grouping the projected features without training; K-means), the
network evaluated on the held-out and the training rooms, and the showcase files
(``view.html``, PLY files of the first held-out room).
"""

from __future__ import annotations

from typing import Optional, Sequence

from logosp.pipeline.job import JobSpec

__all__ = ["DEMO_DEFAULTS", "run_demo"]

#: The demo job's defaults where they differ from :class:`~logosp.pipeline.job.JobSpec`'s.
#: Res16FPN18 at half the authors' widths (32, 64, 128, 256) is faster per step on a CPU
#: core (``benchmarks/README.md``), so the demo trains for more steps.
DEMO_DEFAULTS = {"workers": 0, "train_workers": 0, "views": 1, "baselines": True,
                 "showcase": True, "eval_train": True, "model_planes": (16, 32, 64, 128),
                 "seed": 0, "encoder_without_weights": "handcrafted"}


def run_demo(out, *, n_scenes: int = 20, n_val: Optional[int] = None, seed: int = 0,
             grouper: str = "sparse", workers: int = 0, preset: str = "demo-paper",
             overrides: Sequence[str] = (), weights: Optional[str] = None,
             n_points: int = 20000, n_frames: int = 6, image_size=(120, 160),
             train: bool = True, distill: bool = True, model_planes=(16, 32, 64, 128),
             verbose: bool = True) -> dict:
    """Run the demo end to end (``python jobs/demo.py``) and return its ``metrics.json``.

    Parameters
    ----------
    out : str or PathLike
        Output folder (:class:`~logosp.pipeline.job.JobSpec`).
    n_scenes, n_val, n_points, n_frames, image_size
        The rooms (:class:`~logosp.data.synthetic.SyntheticReader`).
    seed : int, default=0
        Seeds the rooms, superpoints, growing, K-means, the grouper and training.
    grouper : {"sparse", "dense", "kmeans", "distributed"}, default="sparse"
    workers : int, default=0
        0 runs everything in this process; N >= 1 runs per-scene stages as N Ray tasks and
        training on a Ray Train group of N workers.
    preset, overrides, weights, distill, model_planes
        As :class:`~logosp.pipeline.job.JobSpec`; without ``weights`` the weight-free
        descriptor encoder is used.
    train : bool, default=True
        False stops after grouping the projected features (no network).
    verbose : bool, default=True
        Print the job's log.

    Raises
    ------
    InputError, ConfigError
        A bad argument, before any work.
    """
    from logosp.pipeline.runner import run_job

    d = {k: v for k, v in DEMO_DEFAULTS.items() if k not in ("encoder_without_weights",)}
    spec = JobSpec(**{**d, "dataset": "demo", "out": str(out), "seed": seed,
                      "grouper": grouper, "workers": workers, "train_workers": workers,
                      "preset": preset, "overrides": tuple(overrides), "weights": weights,
                      "encoder": "dinov2" if weights else "handcrafted", "train": train,
                      "distill": distill, "model_planes": tuple(model_planes),
                      "reader_options": {"n_scenes": n_scenes, "n_val": n_val,
                                         "n_points": n_points, "n_frames": n_frames,
                                         "image_size": tuple(image_size)}})
    return run_job(spec, log=print if verbose else (lambda *a, **k: None)).metrics
