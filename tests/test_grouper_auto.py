"""``--grouper auto`` (the jobs' default) and the distributed grouper with
``grouper.max_graph_size``: which grouper a job gets and why, and the subsample grouped on
Ray workers as the single process groups it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from logosp.config import GrouperConfig
from logosp.distributed import DistributedSuperpointGrouping, make_distributed_grouper
from logosp.distributed.grouping import graph_subsample
from logosp.exceptions import ConfigError
from logosp.grouping import GFTGrouper, group_superpoints, make_unit_mixture
from logosp.pipeline import train
from logosp.pipeline.job import JobSpec, plan_job
from logosp.pipeline.train import AUTO_DISTRIBUTED_ROWS, choose_grouper
from logosp.training.spec import TrainSpec

REPO = Path(__file__).resolve().parents[1]


def test_auto_groups_on_ray_workers_only_under_ray_past_the_threshold():
    big, small = AUTO_DISTRIBUTED_ROWS, AUTO_DISTRIBUTED_ROWS - 1
    assert choose_grouper("auto", uses_ray=True, n_superpoints=big)[0] == "distributed"
    assert choose_grouper("auto", uses_ray=True, n_superpoints=small)[0] == "sparse"
    grouper, why = choose_grouper("auto", uses_ray=False, n_superpoints=100 * big)
    assert (grouper, why) == ("sparse", "no Ray in this run (--workers 0 --train-workers 0)")
    # the graph is what costs: a subsample below the threshold stays in process
    grouper, why = choose_grouper("auto", uses_ray=True, n_superpoints=10 * big,
                                  max_graph_size=30000)
    assert grouper == "sparse" and f"a graph of 30,000 of up to {10 * big:,}" in why
    assert choose_grouper("auto", uses_ray=True, n_superpoints=None)[0] == "sparse"
    # a grouper given is kept, whatever the size
    assert choose_grouper("dense", uses_ray=True, n_superpoints=big) == ("dense", "")
    assert choose_grouper("distributed", uses_ray=False, n_superpoints=1) == ("distributed", "")


def test_the_plan_says_what_auto_chose_and_why(tmp_path, monkeypatch):
    # the demo's 20 generated rooms at growing.m_first=40 superpoints: up to 800 per round
    def plan(**kw):
        return plan_job(JobSpec("demo", str(tmp_path / "out"), encoder="handcrafted",
                                train_workers=0, **kw))

    assert JobSpec("demo", "o").grouper == "auto"
    p = plan(workers=0)
    assert p.spec.grouper == "sparse"
    assert ("grouper=sparse (auto: no Ray in this run (--workers 0 --train-workers 0))"
            in p.describe()[3])
    p = plan(workers=2)
    assert p.spec.grouper == "sparse" and p.spec.uses_cluster
    assert (f"(auto: a graph of up to 800 superpoints, fewer than the "
            f"{AUTO_DISTRIBUTED_ROWS:,} from which Ray workers pay)") in p.describe()[3]
    monkeypatch.setattr(train, "AUTO_DISTRIBUTED_ROWS", 500)
    p = plan(workers=2)
    assert p.spec.grouper == "distributed"
    assert "grouping on 2 Ray worker(s)" in p.describe()[5]
    assert ("grouper=distributed (auto: Ray is used and a graph of up to 800 superpoints "
            "is at least the 500 from which Ray workers pay)") in p.describe()[3]
    assert plan(workers=0).spec.grouper == "sparse"
    p = plan(workers=2, grouper="sparse")  # given, not chosen: no reason printed
    assert p.spec.grouper == "sparse" and "(auto" not in p.describe()[3]
    with pytest.raises(ConfigError, match="grouper: 'auto' is chosen by the job"):
        train.with_grouping(TrainSpec(cfg=p.cfg, store="s", names=("a",), run_dir="r",
                                      grouper="auto"))


def _scans(root: Path) -> Path:
    rng = np.random.default_rng(0)
    root.mkdir()
    for name in ("a", "b"):
        np.save(root / f"{name}.npy", np.c_[rng.random((300, 3)) * 4,
                                            rng.random((300, 3))].astype(np.float32))
    return root


def test_scans_job_takes_grouper_auto_and_distributed_and_refuses_a_bad_one(tmp_path):
    root = _scans(tmp_path / "scans")

    def job(*args):
        return subprocess.run([sys.executable, str(REPO / "jobs" / "scans.py"), "--root",
                               str(root), "--out", str(tmp_path / "out"), "--classes", "3",
                               "--check", *args], capture_output=True, text=True, timeout=300,
                              cwd=REPO, check=False)

    r = job("--grouper", "bogus")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.splitlines() == [(
        "jobs/scans.py: error: argument --grouper: invalid choice: 'bogus' (choose from "
        "'sparse', 'dense', 'kmeans', 'distributed', 'auto'); see jobs/scans.py --help")]
    r = job("--workers", "1")  # --grouper auto is the default
    assert r.returncode == 0, r.stderr
    assert "grouper=sparse (auto: a graph of up to 160 superpoints, fewer than" in r.stdout
    r = job("--workers", "0", "--train-workers", "0", "--grouper", "distributed",
            "--preset", "scans-authors_code")  # max_graph_size is no longer refused
    assert r.returncode == 0, r.stderr
    assert "grouper=distributed\n" in r.stdout and "grouping on 2 Ray worker(s)" in r.stdout


def test_graph_subsample_is_the_single_process_draw():
    X, _ = make_unit_mixture(500, 8, 3, noise=0.2, random_state=1)
    est = GFTGrouper(n_classes=3, n_groups=4, affinity="knn", max_graph_size=200,
                     random_state=7, n_init=1).fit(X)
    np.testing.assert_array_equal(graph_subsample(500, 200, 7), est.graph_indices_)
    np.testing.assert_array_equal(graph_subsample(150, 200, 7), np.arange(150))
    np.testing.assert_array_equal(graph_subsample(150, None, 7), np.arange(150))


@pytest.mark.ray
@pytest.mark.filterwarnings("ignore::logosp.exceptions.ConvergenceWarning")
def test_max_graph_size_fits_the_subsample_on_the_workers(ray_local):
    X, _ = make_unit_mixture(600, 16, 3, noise=0.2, random_state=0)
    g = GrouperConfig(n_classes=3, n_groups=4, n_init=2, max_graph_size=250)
    # one worker reserving no CPU (the shared 2-CPU head may be busy with other tests), kept
    # for the reference fit below (the conftest ends it after the module)
    grouping = DistributedSuperpointGrouping("distributed", g, num_workers=1,
                                             num_cpus_per_worker=0, chunk_rows=80,
                                             keep_workers=True)
    for block in np.array_split(X, 6):  # one block per scene
        grouping.add(block)
    labels, centroids, info = grouping.group()
    gidx = graph_subsample(600, 250, g.random_state)
    assert info["n_graph_rows"] == 250 and info["worker_rows"] == [250]
    est = grouping.grouper_
    # the workers fitted the subsample, in the single process's order: the same fit as the
    # one given those rows from this process
    ref = make_distributed_grouper(g, 250, num_workers=1, num_cpus_per_worker=0).fit([X[gidx]])
    np.testing.assert_array_equal(est.labels_, ref.labels_)
    np.testing.assert_allclose(centroids, ref.cluster_centers_, rtol=0, atol=1e-6)
    # every row labelled as GFTGrouper labels them: the cosine argmax to the centroids
    np.testing.assert_array_equal(labels, ref.predict(X))
    # and the single process on the same subsample (the distributed grouper's tolerance)
    single, _, _ = group_superpoints("sparse", X, g)
    assert adjusted_rand_score(single, labels) >= 0.95
