"""Confusion and global-pattern plots, pattern energies and class signatures."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from logosp.evaluation import (
    pattern_energy,
    pattern_signatures,
    plot_confusion,
    plot_global_patterns,
    plot_grouper_patterns,
)
from logosp.exceptions import InputError


def _valid_png(path):
    assert path.stat().st_size > 0
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.format == "PNG"
        return im.size, np.asarray(im.convert("RGB"))


def test_confusion_plot_of_a_diagonal(tmp_path):
    cm = np.diag([50, 30, 20])
    size, pixels = _valid_png(plot_confusion(cm, ["a", "b", "c"], tmp_path / "sub" / "cm.png"))
    assert size[0] > 100 and size[1] > 100
    assert pixels.std() > 0  # something was drawn
    # No temporary file is left behind by the atomic write.
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["cm.png"]


def test_confusion_plot_options_and_errors(tmp_path):
    cm = np.array([[5, 1], [0, 0]])  # a class never predicted: its row stays zero
    for norm in ("rows", "columns", None):
        _valid_png(plot_confusion(cm, None, tmp_path / f"{norm}.png", normalize=norm))
    with pytest.raises(InputError, match="square"):
        plot_confusion(np.zeros((2, 3)), None, tmp_path / "x.png")
    with pytest.raises(InputError, match="names"):
        plot_confusion(cm, ["a"], tmp_path / "x.png")
    with pytest.raises(InputError, match="non-negative"):
        plot_confusion(-cm, None, tmp_path / "x.png")
    with pytest.raises(InputError, match="normalize"):
        plot_confusion(cm, None, tmp_path / "x.png", normalize="all")
    assert not (tmp_path / "x.png").exists()


def test_pattern_signatures_hand_example():
    U = np.array([[1.0, 0.5, 0.0],
                  [1.0, -0.5, 2.0],
                  [0.0, 1.0, 3.0],
                  [4.0, 4.0, 4.0]])
    y = np.array([0, 0, 1, -1])
    sig = pattern_signatures(U, y, 3)
    # class 0: means (1, 0, 1); class 1: (0, 1, 3); class 2 empty.
    np.testing.assert_array_equal(sig[:2], [[1.0, 0.0, 1.0], [0.0, 1.0, 9.0]])
    assert np.isnan(sig[2]).all()
    with pytest.raises(InputError, match="labels"):
        pattern_signatures(U, np.array([0, 0, 3, 0]), 3)
    with pytest.raises(InputError, match="labels"):
        pattern_signatures(U, np.array([0.0, 0, 1, 1]), 3)


def test_pattern_energy_is_squared_frequency_feature_norm():
    U = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    F = np.array([[3.0, 4.0], [1.0, 0.0], [9.0, 9.0]])
    np.testing.assert_allclose(pattern_energy(U, F), [25.0, 1.0])
    with pytest.raises(InputError, match="features"):
        pattern_energy(U, F[:2])


def test_global_patterns_plot(tmp_path):
    rng = np.random.default_rng(0)
    lam = np.sort(rng.uniform(0.9, 1.1, 40))[::-1]  # any order: drawn by frequency
    energy = rng.exponential(1.0, 40)
    energy[3] = 0.0  # zero energy must not break the log axis
    sig = rng.random((5, 40))
    sig[4] = np.nan  # an empty class
    size, _ = _valid_png(plot_global_patterns(lam, energy, sig, tmp_path / "p.png",
                                              class_names=list("abcde")))
    assert size[0] > 300
    with pytest.raises(InputError, match="pattern_energy"):
        plot_global_patterns(lam, energy[:5], sig, tmp_path / "q.png")
    with pytest.raises(InputError, match="class_signatures"):
        plot_global_patterns(lam, energy, sig[:, :5], tmp_path / "q.png")
    with pytest.raises(InputError, match="class_signatures"):
        plot_global_patterns(lam, energy, -np.ones((2, 40)), tmp_path / "q.png")


def test_grouper_patterns_plot(tmp_path):
    from logosp.grouping import GFTGrouper, make_unit_mixture

    X, y = make_unit_mixture(120, 16, 3, noise=0.05, random_state=0)
    g = GFTGrouper(n_classes=3, n_groups=4, gamma=1.0, n_init=2).fit(X)
    _valid_png(plot_grouper_patterns(g, X, tmp_path / "g.png", labels=y,
                                     class_names=["x", "y", "z"]))
    _valid_png(plot_grouper_patterns(g, X, tmp_path / "g2.png"))
    # The energies it draws are those of the unit rows the grouper built its graph on.
    Xn = X / np.linalg.norm(X, axis=1, keepdims=True)
    e = pattern_energy(g.eigenvectors_, Xn[g.graph_indices_])
    assert e.shape == (g.n_patterns_,) and np.all(e >= 0)
