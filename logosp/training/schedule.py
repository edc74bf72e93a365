"""The training plan: which phases run, in which order, for how many epochs."""

from __future__ import annotations

from logosp.config import Config

__all__ = ["round_schedule", "plan", "phase_epochs"]


def round_schedule(cfg: Config) -> list:
    """``(superpoints per scene, epochs)`` of every segmentation round.

    With regrowing (the paper), pseudo-labels are refreshed every
    ``growing.epochs_per_round`` epochs over ``segment.epochs`` epochs, the superpoint count
    going from ``m_first`` to ``m_last`` over the first ``growing.rounds`` refreshes and
    staying at ``m_last`` after them; with ``growing.hold_last_round`` the ``rounds``-th
    refresh is the last and its round takes all remaining epochs. Without (the authors'
    ScanNet and nuScenes scripts), one clustering at ``m_last`` before all ``segment.epochs``
    epochs.
    """
    g, total = cfg.growing, cfg.segment.epochs
    if not g.regrow:
        return [(g.m_last, total)]
    counts = g.schedule()
    n = -(-total // g.epochs_per_round)
    rounds = [(counts[min(r, len(counts) - 1)], min(g.epochs_per_round, total - r * g.epochs_per_round))
              for r in range(n)]
    if g.hold_last_round and len(rounds) > len(counts):
        k = len(counts)
        rounds = rounds[:k - 1] + [(counts[-1], total - (k - 1) * g.epochs_per_round)]
    return rounds


def plan(spec) -> list:
    """The phases of a :class:`~logosp.training.spec.TrainSpec` in order:
    ``[("distill", -1), ("segment", 0), ...]``."""
    phases = [("distill", -1)] if spec.distill else []
    phases += [("segment", r) for r in range(len(round_schedule(spec.cfg)))]
    return phases


def phase_epochs(spec, phase: str, r: int = -1) -> int:
    """Epochs of phase ``phase`` (round ``r`` for segmentation)."""
    if phase == "distill":
        return spec.cfg.distill.epochs
    return round_schedule(spec.cfg)[r][1]
