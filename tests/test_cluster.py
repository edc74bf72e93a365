"""Cluster files that deploy: every manifest's job command parses with the job's own argument
parser and passes what the job requires; every object a manifest references (volume claims,
secrets, config maps, images, variables) is defined in ``cluster/`` or documented in
``cluster/README.md`` with the command that makes it; Ray's token reaches every Ray container;
the paths are on a disk every pod mounts or in a bucket; GPUs are used; and every file pins
the one Ray version the images install."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]

from logosp.cli.run import build_parser  # noqa: E402
from logosp.distributed.prepare import TASK_MEMORY  # noqa: E402

MANIFESTS = sorted((REPO / "cluster").rglob("*.yaml"))
README = (REPO / "cluster" / "README.md").read_text()
_VAR = re.compile(r"\$\{(\w+)\}")


def _documented_variables() -> dict:
    """``name -> example`` of the README's variables table."""
    return dict(re.findall(r"^\| `(\w+)` \| `([^`]+)` \|", README, re.M))


def _load(path: Path) -> dict:
    """The manifest with its ``${VAR}`` s replaced by the README's examples."""
    examples = _documented_variables()
    return yaml.safe_load(_VAR.sub(lambda m: examples[m.group(1)], path.read_text()))


def _is_job_manifest(doc: dict) -> bool:
    return doc.get("kind") in ("RayJob", "RayCluster") or "cluster_name" in doc


JOB_MANIFESTS = [p for p in MANIFESTS if _is_job_manifest(_load(p))]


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
    """(group name, pod spec, rayStartParams, group) of a RayCluster spec."""
    head = spec["headGroupSpec"]
    pods = [("head", head["template"]["spec"], head.get("rayStartParams", {}), head)]
    for g in spec.get("workerGroupSpecs", []):
        pods.append((g["groupName"], g["template"]["spec"], g.get("rayStartParams", {}), g))
    return pods


def _ray_spec(doc: dict) -> dict:
    return doc["spec"]["rayClusterSpec"] if doc["kind"] == "RayJob" else doc["spec"]


def _containers(doc: dict) -> list:
    """Every container of a KubeRay manifest: Ray's, and a RayJob's submitter."""
    out = [c for p in _pods(_ray_spec(doc)) for c in p[1]["containers"]]
    sub = doc["spec"].get("submitterPodTemplate") if doc["kind"] == "RayJob" else None
    return out + (sub["spec"]["containers"] if sub else [])


def _shared_mounts(pod: dict) -> set:
    pvcs = {v["name"] for v in pod.get("volumes", []) if "persistentVolumeClaim" in v}
    return {m["mountPath"] for c in pod["containers"] for m in c.get("volumeMounts", [])
            if m["name"] in pvcs}


def _gpus(pod: dict) -> int:
    return max(int(c.get("resources", {}).get("limits", {}).get("nvidia.com/gpu", 0))
               for c in pod["containers"])


def _bytes(quantity: str) -> int:
    units = {"Ki": 1 << 10, "Mi": 1 << 20, "Gi": 1 << 30, "Ti": 1 << 40}
    for suffix, mult in units.items():
        if quantity.endswith(suffix):
            return int(float(quantity[:-2]) * mult)
    return int(quantity)


def _cpus(quantity: str) -> float:
    return float(quantity[:-1]) / 1000 if quantity.endswith("m") else float(quantity)


def _under(path: str, mounts: set) -> bool:
    return any(path == m or path.startswith(m.rstrip("/") + "/") for m in mounts)


def _env(container: dict) -> dict:
    return {e["name"]: e for e in container.get("env", [])}


def _references(node, found: dict) -> dict:
    """``{"claims": {name}, "secrets": {name: {key: optional}}, "configmaps": {name}}`` of
    everything a manifest refers to by name, anywhere in it."""
    if isinstance(node, dict):
        if "claimName" in node:
            found["claims"].add(node["claimName"])
        if "secretKeyRef" in node:
            ref = node["secretKeyRef"]
            found["secrets"].setdefault(ref["name"], {})[ref["key"]] = bool(ref.get("optional"))
        if "secretRef" in node:
            found["secrets"].setdefault(node["secretRef"]["name"], {})
        if "secretName" in node:
            found["secrets"].setdefault(node["secretName"], {})
        if "configMapKeyRef" in node:
            found["configmaps"].add(node["configMapKeyRef"]["name"])
        if "configMap" in node or "configMapRef" in node:
            found["configmaps"].add((node.get("configMap") or node["configMapRef"])["name"])
        for v in node.values():
            _references(v, found)
    elif isinstance(node, list):
        for v in node:
            _references(v, found)
    return found


def test_manifests_exist():
    names = {p.name for p in MANIFESTS}
    assert {"raycluster.yaml", "rayjob-nuscenes.yaml", "rayjob-nuscenes-s3.yaml", "pvc.yaml",
            "aws-autoscaler.yaml"} <= names


def test_every_variable_is_documented_with_an_example():
    examples = _documented_variables()
    for path in MANIFESTS:
        for name in _VAR.findall(path.read_text()):
            assert name in examples, f"{path.name}: ${{{name}}} is not in cluster/README.md"
    image = examples["LOGOSP_IMAGE"]
    assert re.fullmatch(r"[\w.\-]+(:\d+)?(/[\w.\-]+)+/logosp:\d+\.\d+\.\d+", image), image
    version = re.search(r'^version = "([^"]+)"', (REPO / "pyproject.toml").read_text(), re.M)
    assert image.endswith(":" + version.group(1)), "the example image is not this version"


def test_images_are_named_by_the_variable_with_build_and_push_commands():
    for tag, dockerfile in (('"$LOGOSP_IMAGE"', "cpu"), ('"$LOGOSP_IMAGE-cuda"', "cuda")):
        assert (f"docker build -f docker/Dockerfile.{dockerfile} -t {tag} . && "
                f"docker push {tag}") in README
    for path in JOB_MANIFESTS:
        text = path.read_text()
        assert "image: ${LOGOSP_IMAGE}" in text, path.name
        # Unqualified local tags pull from nowhere (ErrImagePull).
        for image in re.findall(r"image: (\S+)", text):
            assert image in ("${LOGOSP_IMAGE}", "${LOGOSP_IMAGE}-cuda"), (path.name, image)


@pytest.mark.parametrize("path", [p for p in MANIFESTS if _load(p).get("kind")],
                         ids=lambda p: p.name)
def test_every_referenced_object_is_defined_or_documented(path):
    defined = {(d["kind"], d["metadata"]["name"]) for p in MANIFESTS
               for d in [_load(p)] if d.get("kind")}
    refs = _references(_load(path), {"claims": set(), "secrets": {}, "configmaps": set()})
    for claim in refs["claims"]:
        assert ("PersistentVolumeClaim", claim) in defined, f"{path.name}: claim {claim}"
    for secret, keys in refs["secrets"].items():
        made = re.search(rf"kubectl create secret generic {secret} ((?:.|\\\n)*?)\n```", README)
        assert made, f"{path.name}: Secret {secret} is neither defined nor documented"
        for key in keys:
            assert f"--from-literal={key}=" in made.group(1), (secret, key)
    for cm in refs["configmaps"]:
        assert ("ConfigMap", cm) in defined or f"kubectl create configmap {cm}" in README, cm


@pytest.mark.parametrize("path", JOB_MANIFESTS, ids=lambda p: p.name)
def test_ray_token_reaches_every_ray_process(path):
    doc = _load(path)
    if "cluster_name" in doc:  # `ray up` ships ~/.ray/auth_token when auth_mode is token
        assert doc["auth_mode"] == "token"
        assert "auth_mode: token" in README
        return
    for c in _containers(doc):
        env = _env(c)
        assert env.get("RAY_AUTH_MODE", {}).get("value") == "token", (path.name, c["name"])
        ref = env["RAY_AUTH_TOKEN"]["valueFrom"]["secretKeyRef"]
        assert ref["name"] == "logosp-ray-token", (path.name, c["name"])


@pytest.mark.parametrize("path", JOB_MANIFESTS, ids=lambda p: p.name)
def test_manifest_job_commands_parse_and_use_the_cluster(path):
    doc = _load(path)
    cmds = _job_commands(path, doc)
    assert cmds, f"{path.name}: no job command (RayJob entrypoint or '# ray job submit' line)"
    if doc.get("kind") in ("RayJob", "RayCluster"):
        pods = _pods(_ray_spec(doc))
        shared = set.intersection(*(_shared_mounts(p[1]) for p in pods))
        gpu_groups = [p for p in pods[1:] if _gpus(p[1]) > 0]
        max_gpu_workers = sum(p[3].get("maxReplicas", p[3].get("replicas", 0)) * _gpus(p[1])
                              for p in gpu_groups)
        for name, pod, params, *_ in gpu_groups:
            assert params.get("num-gpus") == str(_gpus(pod)), f"{path.name}: group {name}"
        # The head schedules; per-scene tasks (1 CPU, 1 GiB to read a scene) fit per CPU.
        assert pods[0][2].get("num-cpus") == "0", path.name
        for name, pod, *_ in pods[1:]:
            lim = pod["containers"][0]["resources"]["limits"]
            assert _bytes(lim["memory"]) / _cpus(lim["cpu"]) >= TASK_MEMORY, (path.name, name)
        containers = [c for p in pods for c in p[1]["containers"]]
    else:  # the Ray autoscaler config: Ray's own schema, EFS mounted into the containers
        from ray.autoscaler._private.util import prepare_config, validate_config

        validate_config(prepare_config(doc))
        opts = " ".join(doc["docker"].get("run_options", []))
        shared = {m.split(":")[1] for m in re.findall(r"--volume (\S+)", opts)}
        assert shared and any("mount" in c and "/data" in c
                              for c in doc.get("initialization_commands", [])), path.name
        gpu_groups = [t for t in doc["available_node_types"].values()
                      if t.get("resources", {}).get("GPU")]
        max_gpu_workers = sum(t["max_workers"] * t["resources"]["GPU"] for t in gpu_groups)
        pods, containers = [], []
    for cmd in cmds:
        script, args = _parse(cmd)
        assert args.weights, f"{path.name}: {cmd} lacks --weights"
        assert args.workers == "auto", f"{path.name}: --workers caps the tasks in flight"
        paths = [getattr(args, what) for what in ("root", "out", "weights")]
        if all(p.startswith("s3://") for p in paths):
            # The object-store variant: no disk, credentials from a Secret in every container.
            for c in containers:
                env = _env(c)
                for var in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_REGION"):
                    assert env[var]["valueFrom"]["secretKeyRef"]["name"] == "logosp-s3", var
            assert not any(p[1].get("volumes") for p in pods), path.name
        else:
            assert shared, f"{path.name}: no shared file system mounted on every node"
            for what, p in zip(("root", "out", "weights"), paths):
                assert _under(p, shared), f"{path.name}: --{what} {p} is not on {shared}"
        if gpu_groups:
            assert args.device == "cuda" and args.gpu, f"{path.name}: the GPU group idles"
            assert 1 <= args.train_workers <= max_gpu_workers, (args.train_workers,
                                                                max_gpu_workers)
        if script.is_absolute():  # runs the image's copy of the jobs
            assert str(script.parent.parent) == "/opt/logosp"


def test_one_ray_version_everywhere():
    import ray

    version = _pinned_ray()
    assert ray.__version__ == version, "the venv runs another Ray than pyproject.toml pins"
    for path in MANIFESTS:
        doc = _load(path)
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
