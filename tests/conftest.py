"""Shared fixtures: the real sample data folder and a Ray session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"

os.environ.setdefault("LOGOSP_NO_PROGRESS", "1")


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """Tests run torch on one thread (see logosp.utils.threads for why)."""
    from logosp.utils.threads import limit_torch_threads

    limit_torch_threads()


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (real samples); tests using it skip when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real sample data not present at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def ray_local():
    """A Ray session for the whole test run: the cluster named by ``$RAY_ADDRESS`` (CI starts
    ``ray start --head --num-cpus 2``), else a local 2-CPU instance started here."""
    ray = pytest.importorskip("ray")
    from logosp.distributed import init_ray

    started_here = not ray.is_initialized()
    init_ray(num_cpus=2)
    yield ray
    if started_here:
        ray.shutdown()


@pytest.fixture(scope="session")
def ray_dashboard() -> str:
    """The Ray head's dashboard that ``ray job submit`` talks to (CI starts
    ``ray start --head``); tests using it skip when none is up."""
    import urllib.error
    import urllib.request

    url = "http://127.0.0.1:8265"
    try:
        urllib.request.urlopen(url + "/api/version", timeout=2)
    except urllib.error.HTTPError:
        pass  # up, and asking for Ray's auth token (which `ray job submit` sends)
    except OSError:
        pytest.skip("no Ray dashboard at 127.0.0.1:8265 (CI starts `ray start --head`)")
    return url


@pytest.fixture(scope="session")
def tiny_demo_store(tmp_path_factory) -> Path:
    """A demo store of three small rooms (5,000 points, 4 frames of 60 x 80; about 100
    superpoints with a feature), nothing trained: for the pseudo-label step's tests.
    Read it only (tests write their runs elsewhere)."""
    from logosp.pipeline.demo import run_demo

    out = tmp_path_factory.mktemp("tiny")
    run_demo(out, train=False, n_scenes=3, n_val=1, n_points=5000, n_frames=4,
             image_size=(60, 80), verbose=False)
    return out / "store"
