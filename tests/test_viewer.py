"""The viewer: views from arrays, stores and prediction files; the page in headless Chromium.

The browser tests open pages in Debian's Chromium (SwiftShader WebGL) through Selenium and
skip only when the browser is not installed (``.ci/run`` installs it).
"""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import missing_infra

from logosp.data.store import SceneStore
from logosp.data.classes import DEMO_CLASSES
from logosp.exceptions import InputError
from logosp.viewer import make_view, render_view, superpoint_patterns, write_view
from logosp.viewer.sources import load_view

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
import _browser  # noqa: E402

C = len(DEMO_CLASSES)
N_POINTS = 20000


def _features(labels, rng, dim=16):
    """Per-point features that separate the classes (a class direction plus noise)."""
    basis = np.random.default_rng(123).standard_normal((C, dim))
    f = basis[np.maximum(labels, 0)] + 0.3 * rng.standard_normal((labels.size, dim))
    return f.astype(np.float32)


@pytest.fixture(scope="session")
def view_store(tmp_path_factory):
    """A store of three generated rooms: two 'training' rooms with features, superpoints and
    a prediction (true labels, permuted, 15 % noise), one held-out room with points only."""
    from logosp.config import get_preset
    from logosp.data.synthetic import make_room
    from logosp.superpoints import compute

    sp = get_preset("demo-paper").superpoints.params()
    method, voxel, min_pts = sp.pop("method"), sp.pop("voxel_size"), sp.pop("min_points")
    root = tmp_path_factory.mktemp("viewer") / "store"
    store = SceneStore(root)
    store.set_attrs(dataset="demo", class_names=list(DEMO_CLASSES))
    rng = np.random.default_rng(0)
    perm = rng.permutation(C)
    for i in range(3):
        s = make_room(i, n_points=N_POINTS, n_frames=0, name=f"room_{i:04d}")
        store.write(s)
        if i == 2:
            continue
        store.write_array(s.name, "features", _features(s.labels, rng))
        store.write_array(s.name, "feature_mask", np.ones(s.n_points, bool))
        store.write_array(s.name, "superpoints", compute(
            s.xyz, s.rgb, method=method, voxel_size=voxel, min_points=min_pts, **sp))
        pred = perm[s.labels]
        noise = rng.random(s.n_points) < 0.15
        pred[noise] = rng.integers(0, C, int(noise.sum()))
        store.write_array(s.name, "prediction", pred.astype(np.int64))
    return root


@pytest.fixture(scope="session")
def store_page(view_store, tmp_path_factory):
    view = load_view(view_store, scene="room_0000")
    return write_view(tmp_path_factory.mktemp("pages") / "room.html", view), view


@pytest.fixture(scope="module")
def browser():
    why = _browser.missing()
    if why:
        missing_infra(why, "the viewer's tests need a headless Chromium")
    with _browser.Browser(width=1100, height=700) as b:
        yield b


# --------------------------------------------------------------------- without a browser
def test_make_view_matches_clusters_to_classes():
    rng = np.random.default_rng(1)
    gt = rng.integers(0, 4, 500)
    gt[:10] = -1
    perm = np.array([2, 0, 3, 1])
    v = make_view("s", rng.random((500, 3)), prediction=perm[np.maximum(gt, 0)],
                  ground_truth=gt, class_names=["a", "b", "c", "d"])
    assert np.array_equal(v.prediction[10:], gt[10:])          # matched back to classes
    assert v.class_iou["a"] == pytest.approx(1.0) and v.metrics["OA"] == pytest.approx(1.0)
    assert v.modes == ["prediction", "ground_truth"]
    # Without ground truth the ids are clusters, and the page says so.
    u = make_view("s", rng.random((500, 3)), prediction=gt)
    assert u.prediction_names[0] == "cluster 0" and u.class_iou is None


def test_view_metrics_follow_the_evaluation():
    from logosp.evaluation import segmentation_metrics

    rng = np.random.default_rng(2)
    gt = rng.integers(-1, 6, 3000)
    pred = np.where(rng.random(3000) < 0.6, gt + 7, rng.integers(0, 9, 3000))   # 13 clusters
    names = list("abcdef")
    v = make_view("s", rng.random((3000, 3)), prediction=pred, ground_truth=gt,
                  class_names=names)
    m = segmentation_metrics(pred, gt, 6, class_names=names)
    for k in ("OA", "mAcc", "mIoU"):
        assert v.metrics[k] == pytest.approx(m[k])
    assert v.class_iou == pytest.approx(m["per_class_iou"])
    assert v.prediction_names[6:] and all("unmatched" in n for n in v.prediction_names[6:])


def test_make_view_rejects_bad_arrays():
    xyz = np.zeros((5, 3))
    with pytest.raises(InputError, match=r"xyz: expected shape \(n_points, 3\)"):
        make_view("s", np.zeros((5, 2)))
    with pytest.raises(InputError, match=r"prediction: expected shape \(5,\)"):
        make_view("s", xyz, prediction=np.zeros(4, int))
    with pytest.raises(InputError, match="ground_truth: class id 3 but only 2"):
        make_view("s", xyz, ground_truth=[0, 1, 3, 0, 0], class_names=["a", "b"])
    with pytest.raises(InputError, match="patterns: given without superpoints"):
        make_view("s", xyz, patterns=np.zeros((2, 2)))


def test_patterns_are_the_graph_eigenvectors_and_extend_to_new_superpoints():
    from logosp.grouping import GFTGrouper, make_unit_mixture

    X, _ = make_unit_mixture(200, 16, 4, noise=0.1, random_state=0)
    g = GFTGrouper(n_classes=4, n_groups=6, affinity="dense", solver="eigh", gamma=1.0)
    vals, info, summ = superpoint_patterns(g, X, scene_rows=np.arange(10), n_show=5)
    U = g.eigenvectors_
    energy = np.sum((U.T @ X) ** 2, axis=1)
    top = np.argsort(-energy)[:5]
    assert np.allclose(vals, U[:10][:, top], atol=1e-6)
    assert [p["rank"] for p in info] == [1, 2, 3, 4, 5] and summ["extended"] == 0
    assert info[0]["energy"] >= info[1]["energy"] > 0
    # A superpoint outside the graph: the affinity-weighted mean of its nearest rows, so a
    # copy of a graph row with one neighbour gets exactly that row's values.
    ext, _, summ = superpoint_patterns(g, X, X[:3], n_show=5, n_neighbors=1)
    assert np.allclose(ext, vals[:3], atol=1e-5) and summ["extended"] == 3


def test_load_view_from_a_store_scene_and_a_prediction_file(view_store, tmp_path):
    v = load_view(view_store, scene="room_0001")
    assert v.modes == ["rgb", "prediction", "ground_truth", "superpoints", "patterns"]
    assert v.metrics["OA"] > 0.8                     # 15 % noise, clusters matched back
    assert v.patterns.shape[0] >= v.superpoints.max() + 1
    assert any("nodes of that graph" in n for n in v.notes)
    # The held-out room has no superpoints: no superpoint or pattern mode, and no error.
    held = load_view(view_store, scene="room_0002")
    assert held.modes == ["rgb", "ground_truth"]
    # A .npy prediction with its store; the scene is named after the file.
    labels = np.zeros(N_POINTS, np.int64)
    np.save(tmp_path / "room_0002.npy", labels)
    p = load_view(tmp_path / "room_0002.npy", cloud=view_store)
    assert p.name == "room_0002" and "prediction" in p.modes
    with pytest.raises(InputError, match=r"needs its cloud"):
        load_view(tmp_path / "room_0002.npy")
    with pytest.raises(InputError, match="no such file or folder"):
        load_view(tmp_path / "missing")


def test_page_is_self_contained(store_page):
    path, _ = store_page
    html = path.read_text(encoding="utf-8")
    # The renderer is the page's own: no library, no URL anywhere, nothing linked.
    assert not re.search(r"https?://|wss?://|//[a-z0-9.-]+\.[a-z]{2,}/", html, re.I), \
        re.findall(r"https?://\S{0,40}", html)[:3]
    assert not re.search(r"""<(script|link|img|iframe)[^>]+(src|href)\s*=""", html, re.I)
    assert "@import" not in html and "url(" not in html and "fetch(" not in html
    assert html.count("<script") == 2      # data (JSON) and the controller
    assert "plotly" not in html.lower()
    assert "webgl2" in html and "gl.POINTS" in html


def test_page_budget_and_sample_are_stated():
    rng = np.random.default_rng(0)
    v = make_view("big", rng.random((30000, 3)))
    html = render_view(v, budget=5000, max_points=20000)
    data = re.search(r'id="logosp-data">(.*?)</script>', html, re.S).group(1)
    import json

    d = json.loads(data)
    assert (d["n_points"], d["n_embedded"], d["budget"]) == (30000, 20000, 5000)
    with pytest.raises(InputError, match="budget: expected an int >= 1"):
        render_view(v, budget=0)


# ------------------------------------------------------------------------- in a browser
def _plot_pixels(b):
    return b.element_screenshot("plot").astype(np.int16)


def _changed(a, b):
    """Share of pixels that differ clearly between two screenshots."""
    return (np.abs(a - b).sum(axis=2) > 30).mean()


def test_page_draws_and_each_colour_mode_changes_the_pixels(browser, store_page):
    path, view = store_page
    browser.requests()                             # drop the log of the start page
    browser.open(path)
    assert browser.js("return document.getElementById('loading').style.display") == "none"
    # Every embedded point is drawn by default (the scene has fewer than a million).
    assert browser.js("return window.logospViewer.frame.count") == view.n_points
    rgb = _plot_pixels(browser)
    bg = np.array([0x1b, 0x1d, 0x21])
    drawn = np.abs(rgb - bg).sum(axis=2) > 30
    assert drawn.mean() > 0.05, f"only {drawn.mean():.3f} of the plot is not background"
    assert rgb[drawn].std(axis=0).mean() > 10      # colours, not one flat fill
    shots = {"rgb": rgb}
    for mode in ("prediction", "ground_truth", "superpoints", "patterns"):
        browser.call("setMode", mode)
        shots[mode] = _plot_pixels(browser)
    for a, b in [("rgb", "prediction"), ("prediction", "superpoints"),
                 ("superpoints", "patterns"), ("rgb", "ground_truth")]:
        diff = _changed(shots[a], shots[b])
        assert diff > 0.02, f"{a} -> {b}: only {diff:.4f} of pixels changed"
    # Another pattern recolours the points too.
    browser.call("setPattern", 1)
    assert _changed(_plot_pixels(browser), shots["patterns"]) > 0.005
    # Ground truth and prediction legends list every class with its IoU.
    browser.call("setMode", "ground_truth")
    legend = browser.js("return document.getElementById('legend').innerText")
    for name in DEMO_CLASSES:
        assert name in legend
    assert legend.count("%") >= C and "IoU" in legend
    browser.call("setMode", "prediction")
    legend = browser.js("return document.getElementById('legend').innerText")
    assert all(name in legend for name in DEMO_CLASSES)
    # A real click on a legend entry hides that class: fewer points drawn, pixels change.
    before, n_before = _plot_pixels(browser), browser.js("return window.logospViewer.drawn")
    k = int(np.bincount(view.prediction[view.prediction >= 0]).argmax())
    browser.driver.find_element("css selector", f"#legend .entry[data-k='{k}']").click()
    browser.call("setSize", 2)                     # waits for the frame after the click
    n_after = browser.js("return window.logospViewer.drawn")
    assert n_after == n_before - int((view.prediction == k).sum())
    assert _changed(_plot_pixels(browser), before) > 0.01
    assert "off" in browser.js(f"return document.querySelector(\"#legend .entry[data-k='{k}']\")"
                               ".className")
    # Views, projection, background, clip: each changes what is drawn.
    shot = _plot_pixels(browser)
    # (The axes are one-pixel lines: a small share of the pixels.)
    for method, args, least in [("topView", [], .01), ("setOrtho", [True], .01),
                                ("frontView", [], .01), ("setBackground", [False], .01),
                                ("setAxes", [True], .001), ("resetView", [], .01)]:
        browser.call(method, *args)
        new = _plot_pixels(browser)
        assert _changed(new, shot) > least, method
        shot = new
    assert "x " in browser.js("return document.getElementById('axis-labels').innerText")
    n_all = browser.js("return window.logospViewer.drawn")
    browser.call("setClip", 50)
    assert 0 < browser.js("return window.logospViewer.drawn") < n_all
    assert _changed(_plot_pixels(browser), shot) > 0.01
    # PNG export: the drawn frame as a PNG image, not a blank one.
    png = browser.js("return window.logospViewer.toPNG()")
    assert png.startswith("data:image/png;base64,")
    import base64
    import io

    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(base64.b64decode(png.split(",", 1)[1]))).convert("RGB"))
    assert img.shape[0] > 100 and img.reshape(-1, 3).std(axis=0).mean() > 10
    # It fetched nothing: the page's requests were the file itself (or in-memory data/blob
    # URLs), and nothing at all went to the network.
    reqs = browser.requests()
    page = [u for u, doc in reqs if doc.startswith("file:")]
    assert page and all(u.split(":", 1)[0] in ("file", "data", "blob") for u in page), page
    assert not [u for u, _ in reqs if u.split(":", 1)[0] in ("http", "https", "ws", "wss")]


def test_clicking_a_point_shows_its_class_superpoint_and_coordinates(browser, store_page):
    from selenium.webdriver.common.action_chains import ActionChains

    path, view = store_page
    browser.open(path)
    browser.call("setSize", 6)
    canvas = browser.driver.find_element("id", "gl")
    w, h = canvas.size["width"], canvas.size["height"]
    info, target = "", None
    # Real mouse clicks at the projected pixel of embedded points near the view's centre.
    for j in range(0, 2000, 97):
        x, y, front = browser.js("return window.logospViewer.project(arguments[0])", j)
        if not (front and 0.2 * w < x < 0.8 * w and 0.2 * h < y < 0.8 * h):
            continue
        ActionChains(browser.driver, duration=0).move_to_element_with_offset(
            canvas, int(round(x)) - w // 2, int(round(y)) - h // 2).click().perform()
        browser.wait("return window.logospViewer.selected >= 0", 10)
        info = browser.js("return document.getElementById('info').innerText")
        target = (x, y)
        break
    assert target is not None and "superpoint" in info and "x, y, z" in info, info
    sel = browser.js("return window.logospViewer.selected")
    # The point reported is one drawn under the cursor: its projection lies within the
    # drawn square (6 px) of the click, Selenium's pixel rounding allowed for.
    px, py, _ = browser.js("return window.logospViewer.project(arguments[0])", sel)
    assert abs(px - target[0]) <= 5 and abs(py - target[1]) <= 5, (px, py, target)
    i = browser.js("return +document.getElementById('info').innerText"
                   ".match(/#([0-9,]+) of the scene/)[1].replace(/,/g, '')")
    shown = re.search(r"x, y, z\s+([-0-9.]+), ([-0-9.]+), ([-0-9.]+) m", info)
    assert np.allclose([float(g) for g in shown.groups()], view.xyz[i], atol=2e-3)
    g = int(view.ground_truth[i])
    truth = re.search(r"true class\s+(.+)", info).group(1).strip()
    assert truth == (view.class_names[g] if g >= 0 else "unlabelled"), (truth, g)
    assert f"superpoint\t{view.superpoints[i]}" in info or \
        f"superpoint {view.superpoints[i]}" in info


def test_point_budget_and_level_of_detail_change_the_drawn_count(browser, tmp_path):
    from selenium.webdriver.common.action_chains import ActionChains

    rng = np.random.default_rng(0)
    n = 40000
    v = make_view("budget", rng.random((n, 3)) * [8, 6, 3], rng.integers(0, 255, (n, 3)))
    path = write_view(tmp_path / "b.html", v, budget=10000)
    browser.open(path)
    assert browser.js("return window.logospViewer.frame.count") == 10000
    assert "10,000 of 40,000" in browser.js("return document.getElementById('budget-note')"
                                            ".innerText")
    shot = _plot_pixels(browser)
    browser.call("setShown", n)
    assert browser.js("return window.logospViewer.frame.count") == n
    assert browser.js("return window.logospViewer.drawn") == n
    assert _changed(_plot_pixels(browser), shot) > 0.01
    # Level of detail: while a real mouse drag turns the view, 5,000 points are drawn; when
    # the mouse is released every shown point again.
    browser.driver.find_element("id", "lod").send_keys("25,000")   # the menu, as a user picks
    assert browser.js("return document.getElementById('lod').value") == "25000"
    browser.call("setLod", 5000)
    canvas = browser.driver.find_element("id", "gl")
    cam = browser.js("return window.logospViewer.camera()")
    chain = ActionChains(browser.driver, duration=50).move_to_element(canvas).click_and_hold()
    for _ in range(6):
        chain = chain.move_by_offset(12, 4)
    chain.perform()
    # (The last frame drawn while moving, not the current one: the page draws every point
    # again 160 ms after the last move, which a loaded machine's round trip can outlast.)
    browser.wait("return window.logospViewer.lastMovingFrame !== null", 10)
    assert browser.js("return window.logospViewer.lastMovingFrame.count") == 5000
    ActionChains(browser.driver).release().perform()
    browser.wait("return !window.logospViewer.frame.moving && "
                 f"window.logospViewer.frame.count === {n}", 10)
    assert browser.js("return window.logospViewer.camera()")["b"] != cam["b"]   # it turned
    # The wheel zooms; with "pan" as the drag, a left drag moves the target, not the frame.
    from selenium.webdriver.common.actions.wheel_input import ScrollOrigin

    cam = browser.js("return window.logospViewer.camera()")
    ActionChains(browser.driver).scroll_from_origin(ScrollOrigin.from_element(canvas), 0,
                                                    300).perform()
    browser.wait(f"return window.logospViewer.camera().dist > {cam['dist'] * 1.05}", 10)
    browser.call("setDrag", "pan")
    cam = browser.js("return window.logospViewer.camera()")
    ActionChains(browser.driver, duration=50).move_to_element(canvas).click_and_hold() \
        .move_by_offset(30, 0).move_by_offset(30, 10).release().perform()
    moved = browser.js("return window.logospViewer.camera()")
    assert moved["target"] != cam["target"] and moved["b"] == cam["b"]
    # A page of a larger scene embeds a uniform sample and says so.
    path = write_view(tmp_path / "c.html", v, max_points=30000)
    browser.open(path)
    note = browser.js("return document.getElementById('budget-note').innerText")
    assert "30,000 of 30,000" in note and "40,000" in note and "sample" in note


def test_a_million_point_page_draws_every_point(browser, tmp_path):
    import time

    rng = np.random.default_rng(0)
    n = 1_000_000
    v = make_view("million", (rng.random((n, 3)) * [20, 15, 4]).astype(np.float32),
                  rng.integers(0, 255, (n, 3)).astype(np.uint8))
    path = write_view(tmp_path / "m.html", v)
    t = time.perf_counter()
    browser.open(path, timeout=300)
    wall = time.perf_counter() - t
    assert browser.js("return window.logospViewer.frame.count") == n     # the default draws all
    img = _plot_pixels(browser)
    assert (np.abs(img - [0x1b, 0x1d, 0x21]).sum(axis=2) > 30).mean() > 0.1
    # Reported, not asserted: the benchmark (benchmarks/viewer_load.py) measures speed.
    print(f"\n1M-point page: first frame {wall:.1f} s after navigation "
          f"({path.stat().st_size / 2 ** 20:.0f} MiB)")


# ------------------------------------------------------------------------------- CLI
def _cli(*args):
    return subprocess.run([sys.executable, "-m", "logosp", "view", *map(str, args)],
                          capture_output=True, text=True, cwd=REPO)


def test_cli_writes_pages_and_fails_in_one_line(view_store, tmp_path, capsys):
    r = _cli(view_store / "scenes" / "room_0001", "--out", tmp_path / "a.html",
             "--budget", "2000")
    assert r.returncode == 0, r.stderr
    assert "modes rgb, prediction, ground_truth, superpoints, patterns" in r.stdout
    # The page embeds the scene's 20,000 points (about 36 bytes each in base64) and no
    # library: far below the 4 MB plotly.js alone used to weigh.
    size = (tmp_path / "a.html").stat().st_size
    assert 20000 * 20 < size < 3_000_000, size
    bad = _cli(tmp_path / "nothing", "--out", tmp_path / "b.html")
    assert bad.returncode == 2 and "no such file or folder" in bad.stderr
    assert bad.stderr.strip().count("\n") == 0, bad.stderr
    from logosp.cli import main

    with pytest.raises(SystemExit):
        main(["view", "--help"])
    helptext = capsys.readouterr().out
    assert "logosp view out/demo --out room.html" in helptext and "--budget" in helptext
