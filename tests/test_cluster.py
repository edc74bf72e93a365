"""Cluster files that run: every manifest's job command parses with the job's own argument
parser, passes what the job requires, uses its GPUs and a shared file system, and every
file pins the one Ray version the images install."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]

from logosp.cli.run import build_parser  # noqa: E402

MANIFESTS = sorted((REPO / "cluster").rglob("*.yaml"))


def _pinned_ray() -> str:
    text = (REPO / "pyproject.toml").read_text()
    m = re.search(r'"ray\[[^\]]*\]==([0-9.]+)"', text)
    assert m, "pyproject.toml must pin ray with ==, e.g. ray[default,train]==2.61.0"
    return m.group(1)


def _job_commands(path: Path, doc: dict) -> list:
    """The job command lines a manifest runs: a RayJob's entrypoint, else the
    ``ray job submit ... -- python jobs/<dataset>.py ...`` lines of its header comment."""
    if doc.get("kind") == "RayJob":
        return [" ".join(doc["spec"]["entrypoint"].split())]
    cmds = []
    for line in path.read_text().splitlines():
        if line.lstrip("# ").startswith("ray job submit"):
            cmds.append(line.split(" -- ", 1)[1].strip())
    return cmds


def _parse(cmd: str):
    argv = shlex.split(cmd)
    assert argv[0] == "python", cmd
    script = Path(argv[1])
    assert script.parent.name == "jobs" and (REPO / "jobs" / script.name).is_file(), cmd
    return script, build_parser(script.stem).parse_args(argv[2:])


def _pods(spec: dict) -> list:
    """(group name, pod spec, rayStartParams) of a RayCluster spec."""
    pods = [("head", spec["headGroupSpec"]["template"]["spec"],
             spec["headGroupSpec"].get("rayStartParams", {}))]
    for g in spec.get("workerGroupSpecs", []):
        pods.append((g["groupName"], g["template"]["spec"], g.get("rayStartParams", {}), g))
    return pods


def _shared_mounts(pod: dict) -> set:
    pvcs = {v["name"] for v in pod.get("volumes", []) if "persistentVolumeClaim" in v}
    return {m["mountPath"] for c in pod["containers"] for m in c.get("volumeMounts", [])
            if m["name"] in pvcs}


def _gpus(pod: dict) -> int:
    return max(int(c.get("resources", {}).get("limits", {}).get("nvidia.com/gpu", 0))
               for c in pod["containers"])


def _under(path: str, mounts: set) -> bool:
    return any(path == m or path.startswith(m.rstrip("/") + "/") for m in mounts)


def test_manifests_exist():
    names = {p.name for p in MANIFESTS}
    assert {"raycluster.yaml", "rayjob-nuscenes.yaml", "aws-autoscaler.yaml"} <= names


@pytest.mark.parametrize("path", MANIFESTS, ids=lambda p: p.name)
def test_manifest_job_commands_parse_and_use_the_cluster(path):
    doc = yaml.safe_load(path.read_text())
    cmds = _job_commands(path, doc)
    assert cmds, f"{path.name}: no job command (RayJob entrypoint or '# ray job submit' line)"
    if doc.get("kind") in ("RayJob", "RayCluster"):
        spec = doc["spec"]["rayClusterSpec"] if doc["kind"] == "RayJob" else doc["spec"]
        pods = _pods(spec)
        shared = set.intersection(*(_shared_mounts(p[1]) for p in pods))
        gpu_groups = [p for p in pods[1:] if _gpus(p[1]) > 0]
        max_gpu_workers = sum(p[3].get("maxReplicas", p[3].get("replicas", 0)) * _gpus(p[1])
                              for p in gpu_groups)
        for name, pod, params, *_ in gpu_groups:
            assert params.get("num-gpus") == str(_gpus(pod)), f"{path.name}: group {name}"
        images = {c["image"] for p in pods for c in p[1]["containers"]}
    else:  # the Ray autoscaler config: Ray's own schema, EFS mounted into the containers
        from ray.autoscaler._private.util import prepare_config, validate_config

        validate_config(prepare_config(yaml.safe_load(path.read_text())))
        opts = " ".join(doc["docker"].get("run_options", []))
        shared = {m.split(":")[1] for m in re.findall(r"--volume (\S+)", opts)}
        assert shared and any("mount" in c and "/data" in c
                              for c in doc.get("initialization_commands", [])), path.name
        gpu_types = [t for t in doc["available_node_types"].values()
                     if t.get("resources", {}).get("GPU")]
        gpu_groups = gpu_types
        max_gpu_workers = sum(t["max_workers"] * t["resources"]["GPU"] for t in gpu_types)
        images = {doc["docker"]["image"], doc["docker"]["worker_image"]} | {
            t.get("docker", {}).get("worker_image") for t in gpu_types} - {None}
    assert shared, f"{path.name}: no shared file system mounted on every node"
    assert images <= {"logosp:cpu", "logosp:cuda"}, images
    for cmd in cmds:
        script, args = _parse(cmd)
        assert args.weights, f"{path.name}: {cmd} lacks --weights"
        for what in ("root", "out", "weights"):
            assert _under(getattr(args, what), shared), \
                f"{path.name}: --{what} {getattr(args, what)} is not on the shared {shared}"
        if gpu_groups:
            assert args.device == "cuda" and args.gpu, f"{path.name}: the GPU group idles"
            assert 1 <= args.train_workers <= max_gpu_workers, (args.train_workers,
                                                                max_gpu_workers)
            assert "logosp:cuda" in images
        if script.is_absolute():  # runs the image's copy of the jobs
            assert str(script.parent.parent) == "/opt/logosp"


def test_one_ray_version_everywhere():
    import ray

    version = _pinned_ray()
    assert ray.__version__ == version, "the venv runs another Ray than pyproject.toml pins"
    for path in MANIFESTS:
        doc = yaml.safe_load(path.read_text())
        if doc.get("kind") == "RayJob":
            assert doc["spec"]["rayClusterSpec"]["rayVersion"] == version, path.name
        elif doc.get("kind") == "RayCluster":
            assert doc["spec"]["rayVersion"] == version, path.name
    for dockerfile in sorted((REPO / "docker").glob("Dockerfile.*")):
        text = dockerfile.read_text()
        assert f"ARG RAY_VERSION={version}" in text, dockerfile.name
        assert '"ray[default,train]==${RAY_VERSION}"' in text, dockerfile.name
        assert "WORKDIR /opt/logosp" in text and "COPY jobs ./jobs" in text, dockerfile.name
        # The images read your own scans in every format (laspy, lazrs, pypcd4).
        assert '".[scans]"' in text, dockerfile.name
