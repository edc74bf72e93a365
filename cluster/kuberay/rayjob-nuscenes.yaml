# KubeRay RayJob: the nuScenes pipeline on a cluster created for the job and torn down after
# it, on a shared disk. Create the volume claim (pvc.yaml) and the Ray token Secret first
# (cluster/README.md), then
#
#   envsubst '$LOGOSP_IMAGE' < cluster/kuberay/rayjob-nuscenes.yaml | kubectl apply -f -
#
# and follow it with `kubectl logs -f job/logosp-nuscenes` (one line per stage and epoch).
#
# Shared file system: the PVC `logosp-data` (pvc.yaml; ReadWriteMany, e.g. NFS/EFS/Filestore)
# is mounted at /data on every pod. It holds the dataset (/data/nuscenes, v1.0 layout), the
# DINOv2 checkpoint (/data/models/dinov2_vits14_pretrain.pth; nothing is downloaded) and the
# job's output (/data/runs/nuscenes: store, runs/<config-hash>/, metrics.json,
# failures.json). Every worker reads and writes the store there; before its first stage the
# job checks that every pod sees it, and names a pod that does not. Without a shared disk,
# use the object-store variant (rayjob-nuscenes-s3.yaml).
#
# GPUs: `--device cuda` runs DINOv2 feature extraction as GPU tasks on the gpu group and
# `--gpu --train-workers 1` trains on one GPU worker (one per replica of the gpu group). The
# cpu group prepares scenes and builds superpoints; `--workers auto` (the default) keeps
# twice the tasks its CPUs fit in flight, so the autoscaler adds cpu pods up to maxReplicas.
# Each per-scene task asks for 1 CPU and its memory (cluster/README.md); evaluation and the
# view pages run as tasks on the workers too, not on the 2-CPU head.
# Token: RAY_AUTH_MODE=token and RAY_AUTH_TOKEN from the Secret `logosp-ray-token` in every
# Ray container and in the submitter. Images: ${LOGOSP_IMAGE} and ${LOGOSP_IMAGE}-cuda
# (cluster/README.md); they install ray==2.61.0 (docker/Dockerfile.*), as rayVersion below.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: logosp-nuscenes
spec:
  entrypoint: >-
    python /opt/logosp/jobs/nuscenes.py --root /data/nuscenes --out /data/runs/nuscenes
    --weights /data/models/dinov2_vits14_pretrain.pth --device cuda --gpu
    --train-workers 1
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  # A failed job keeps its cluster for an hour (the logs and failures.json stay on /data).
  backoffLimit: 0
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      containers:
        - name: ray-job-submitter
          image: ${LOGOSP_IMAGE}
          env:
            - {name: RAY_AUTH_MODE, value: token}
            - name: RAY_AUTH_TOKEN
              valueFrom: {secretKeyRef: {name: logosp-ray-token, key: auth_token}}
          resources:
            requests: {cpu: "500m", memory: 1Gi}
            limits: {cpu: "1", memory: 2Gi}
  rayClusterSpec:
    rayVersion: "2.61.0"
    enableInTreeAutoscaling: true
    headGroupSpec:
      rayStartParams: {dashboard-host: "0.0.0.0", num-cpus: "0"}
      template:
        spec:
          containers:
            - name: ray-head
              image: ${LOGOSP_IMAGE}
              env:
                - {name: RAY_AUTH_MODE, value: token}
                - name: RAY_AUTH_TOKEN
                  valueFrom: {secretKeyRef: {name: logosp-ray-token, key: auth_token}}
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
                image: ${LOGOSP_IMAGE}
                env:
                  - {name: RAY_AUTH_MODE, value: token}
                  - name: RAY_AUTH_TOKEN
                    valueFrom: {secretKeyRef: {name: logosp-ray-token, key: auth_token}}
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
                image: ${LOGOSP_IMAGE}-cuda
                env:
                  - {name: RAY_AUTH_MODE, value: token}
                  - name: RAY_AUTH_TOKEN
                    valueFrom: {secretKeyRef: {name: logosp-ray-token, key: auth_token}}
                resources:
                  requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
                  limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
                volumeMounts: [{name: data, mountPath: /data}]
            volumes: [{name: data, persistentVolumeClaim: {claimName: logosp-data}}]
