"""The ``--quick`` demo settings the benchmark scripts share: tiny rooms and a few epochs, for
checking the plumbing in a minute, not for numbers."""

#: ``run_demo`` keyword arguments: small rooms, few frames, two held-out rooms.
QUICK_DEMO = {"n_points": 6000, "n_frames": 4, "image_size": (60, 80), "n_val": 2}
#: Config overrides: two epochs of each phase, two one-epoch rounds, 12 groups.
QUICK_OVERRIDES = ["distill.epochs=2", "segment.epochs=2", "growing.epochs_per_round=1",
                   "growing.rounds=2", "grouper.n_groups=12"]
