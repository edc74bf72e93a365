"""A job's local paths on a Ray cluster: refused where they would split, and seen by every
node before the first stage.

A local path breaks on a cluster in two ways, both silent until much later:

- **relative under** ``ray job submit``: the job's working directory is Ray's temporary copy
  of the submitted folder (``<temp>/session_*/runtime_resources/working_dir_files/
  _ray_pkg_*/``), one per node and deleted by Ray later, so ``--out runs/mine`` writes a
  store nobody finds and that every node has its own of. :func:`submitted_job` says when
  this process is such a job, and :func:`~logosp.pipeline.job.plan_job` refuses relative
  paths there.
- **absolute but not shared**: a node without the driver's file system writes its own
  store (or reads no dataset). :func:`check_nodes_see` runs one task on every alive node,
  pinned there with ``NodeAffinitySchedulingStrategy``, that checks it sees what the driver
  sees: a probe file the driver has just written into the output folder (an empty folder
  of the same name, e.g. a node-local disk, does not pass), the dataset folder's entries and
  the checkpoint's size.

Bucket URIs (``s3://``, ``gs://``) are the same objects from every node and are not checked.
Nodes that join after the check (autoscaling) are not checked: give them the same mounts.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path
from typing import Mapping, Optional

from logosp.exceptions import ConfigError, InputError

__all__ = ["NODE_CHECK_TIMEOUT_S", "check_nodes_see", "submitted_job"]

#: Seconds a node's check may take: the first task on a node also sets up the job's
#: runtime environment there (its working directory, packages), which can take minutes.
NODE_CHECK_TIMEOUT_S = 300.0

#: The probe file's name in the output folder; removed after the check.
_PROBE = ".logosp-node-check"
#: Dataset entries compared per node: enough to tell an empty or other folder from the
#: dataset, few enough to list quickly on a network file system.
_N_ENTRIES = 16


def submitted_job() -> Optional[str]:
    """The job's working directory, in words, when this process runs under ``ray job
    submit``; None when it does not.

    Ray (2.61) gives a submitted job's entrypoint ``RAY_JOB_CONFIG_JSON_ENV_VAR`` with the
    submission id in its metadata, and runs it in its copy of ``--working-dir``; either
    says so.
    """
    cwd = os.getcwd()
    if f"runtime_resources{os.sep}working_dir_files" in cwd:
        return f"Ray's temporary copy of the working directory ({cwd})"
    try:
        meta = json.loads(os.environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR") or "{}").get(
            "metadata") or {}
    except (ValueError, AttributeError):
        return None
    if meta.get("job_submission_id"):
        return f"the working directory of job {meta['job_submission_id']} ({cwd})"
    return None


def absolute_path(value, option: str) -> str:
    """A local path argument made absolute (``~`` expanded), so that Ray tasks started
    elsewhere read the same folder.

    Parameters
    ----------
    value : str or os.PathLike
        The local path as given (not a URI).
    option : str
        The option, for the message (``"--out"``).

    Raises
    ------
    ConfigError
        A relative path under ``ray job submit`` (:func:`submitted_job`): it names Ray's
        per-node copy of the working directory, which other nodes do not share.
    """
    path = os.path.expanduser(str(value))
    submitted = submitted_job()
    if submitted and not os.path.isabs(path):
        raise ConfigError(f"{option} {path}: a relative path under `ray job submit` names a "
                          f"folder in {submitted}, which other nodes do not share; pass an "
                          "absolute path on a shared file system or a bucket URI "
                          "(s3://..., gs://...)")
    return os.path.abspath(path)


def _probe_of(option: str, path: Path) -> tuple:
    """What a node must see of ``path`` as the driver sees it: ``(option, path, kind,
    expected)``."""
    if path.is_dir():
        names = sorted(os.listdir(path))[:_N_ENTRIES]
        return option, str(path), "entries", names
    return option, str(path), "size", path.stat().st_size


def _node_sees(probes: list) -> list:
    """On one node: ``(option, path, why)`` of each probe it does not see."""
    missing = []
    for option, path, kind, expected in probes:
        p = Path(path)
        if kind == "token":
            try:
                seen = p.read_text() == expected
            except OSError:
                seen = False
            if not seen:
                missing.append((option, str(p.parent), "the driver's probe file is not there "
                                "(another disk at that path, or none)"))
        elif kind == "entries":
            if not p.is_dir():
                missing.append((option, path, "no such folder"))
            elif not all((p / n).exists() for n in expected):
                missing.append((option, path, "the folder lacks the driver's entries "
                                "(another disk at that path)"))
        elif not p.is_file() or p.stat().st_size != expected:
            missing.append((option, path, "no such file, or another size"))
    return missing


def _name(node: dict) -> str:
    name = node.get("NodeName") or node.get("NodeManagerAddress")
    return (f"Ray node {name} (id {node['NodeID'][:12]}, "
            f"{node.get('NodeManagerHostname', '?')})")


def check_nodes_see(out: Path, read: Mapping[str, Path], *,
                    timeout_s: float = NODE_CHECK_TIMEOUT_S) -> int:
    """Check that every alive Ray node sees ``out`` and the ``read`` paths as this process.

    Parameters
    ----------
    out : Path
        The output folder (``--out``), which exists: a probe file is written into it, read
        back on every node and removed.
    read : mapping of str to Path
        Option name (e.g. ``"--root"``) to an existing folder or file every node reads.
    timeout_s : float, default=NODE_CHECK_TIMEOUT_S

    Returns
    -------
    int
        The nodes checked (0 when the cluster is this process's node alone: nothing to do).

    Raises
    ------
    InputError
        One line naming the first node that does not see a path (or did not answer within
        ``timeout_s``), the option and what to do.
    """
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    from logosp.distributed.scenes import init_ray
    from logosp.utils.atomic import atomic_write_text

    init_ray()
    here = ray.get_runtime_context().get_node_id()
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    if all(n["NodeID"] == here for n in nodes):
        return 0
    probe = Path(out) / _PROBE
    # Not a random choice: a value no other run writes at this moment, so a node reading it
    # back reads this file.
    token = f"{socket.gethostname()}:{os.getpid()}:{time.time_ns()}"
    atomic_write_text(probe, token)
    try:
        probes = [("--out", str(probe), "token", token)]
        probes += [_probe_of(opt, Path(p)) for opt, p in read.items()]
        task = ray.remote(num_cpus=0, max_retries=0)(_node_sees)
        refs = {task.options(scheduling_strategy=NodeAffinitySchedulingStrategy(
            n["NodeID"], soft=False)).remote(probes): n for n in nodes}
        ready, late = ray.wait(list(refs), num_returns=len(refs), timeout=timeout_s)
    finally:
        probe.unlink(missing_ok=True)
    for ref in late:
        ray.cancel(ref, force=True)
    if late:
        raise InputError(f"{_name(refs[late[0]])}: did not answer the path check within "
                         f"{timeout_s:.0f} s; see `ray status` (is the node up and can it "
                         "start tasks?)")
    for ref in ready:
        missing = ray.get(ref)
        if missing:
            option, path, why = missing[0]
            raise InputError(f"{option} {path}: not seen from {_name(refs[ref])}: {why}; "
                             "pass a path on a file system every node mounts (the same path "
                             "on each), or a bucket URI (s3://..., gs://...)")
    return len(nodes)
