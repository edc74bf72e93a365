# KubeRay RayJob: the nuScenes pipeline on a cluster created for the job and torn down after
# it. `kubectl apply -f cluster/kuberay/rayjob-nuscenes.yaml`; follow it with
# `kubectl logs -f job/logosp-nuscenes` (one line per stage and per epoch).
#
# Shared file system: the PVC `logosp-data` (ReadWriteMany, e.g. NFS/EFS/Filestore) is
# mounted at /data on every pod. It holds the dataset (/data/nuscenes, v1.0 layout), the
# DINOv2 checkpoint (/data/models/dinov2_vits14_pretrain.pth; nothing is downloaded) and the
# job's output (/data/runs/nuscenes: store, runs/<config-hash>/, metrics.json,
# failures.json). Every worker reads and writes the store there, so it must be shared.
#
# GPUs: `--device cuda` runs DINOv2 feature extraction as GPU tasks on the gpu group and
# `--gpu --train-workers 1` trains on one GPU worker (one per replica of the gpu group);
# the cpu group prepares scenes and builds superpoints (`--workers 8` in flight).
# The image installs ray==2.61.0 (docker/Dockerfile.*), the same as rayVersion below.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: logosp-nuscenes
spec:
  entrypoint: >-
    python /opt/logosp/jobs/nuscenes.py --root /data/nuscenes --out /data/runs/nuscenes
    --weights /data/models/dinov2_vits14_pretrain.pth --device cuda --gpu
    --workers 8 --train-workers 1
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  # A failed job keeps its cluster for an hour (the logs and failures.json stay on /data).
  backoffLimit: 0
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams: {dashboard-host: "0.0.0.0", num-cpus: "0"}
      template:
        spec:
          containers:
            - name: ray-head
              image: logosp:cpu
              resources:
                requests: {cpu: "2", memory: 8Gi}
                limits: {cpu: "2", memory: 8Gi}
              volumeMounts: [{name: data, mountPath: /data}]
          volumes: [{name: data, persistentVolumeClaim: {claimName: logosp-data}}]
    workerGroupSpecs:
      - groupName: cpu
        replicas: 4
        minReplicas: 0
        maxReplicas: 8
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: logosp:cpu
                resources:
                  requests: {cpu: "8", memory: 32Gi}
                  limits: {cpu: "8", memory: 32Gi}
                volumeMounts: [{name: data, mountPath: /data}]
            volumes: [{name: data, persistentVolumeClaim: {claimName: logosp-data}}]
      - groupName: gpu
        replicas: 1
        minReplicas: 1
        maxReplicas: 2
        rayStartParams: {num-gpus: "1"}
        template:
          spec:
            containers:
              - name: ray-worker
                image: logosp:cuda
                resources:
                  requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
                  limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
                volumeMounts: [{name: data, mountPath: /data}]
            volumes: [{name: data, persistentVolumeClaim: {claimName: logosp-data}}]
