# KubeRay RayJob: the nuScenes pipeline on an object store, no shared disk. The dataset, the
# DINOv2 checkpoint and the outputs live in the bucket ${LOGOSP_BUCKET} (s3://; an
# S3-compatible server works with AWS_ENDPOINT_URL in the Secret). Create the Secrets first
# (cluster/README.md: `logosp-s3` with the credentials, `logosp-ray-token`), then
#
#   envsubst '$LOGOSP_IMAGE $LOGOSP_BUCKET' < cluster/kuberay/rayjob-nuscenes-s3.yaml | kubectl apply -f -
#
# and follow it with `kubectl logs -f job/logosp-nuscenes-s3`.
#
# Object store: --root, --out and --weights are bucket URIs, read and written by every pod
# through pyarrow.fs with the standard variables (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY,
# AWS_REGION, optionally AWS_ENDPOINT_URL) from the Secret `logosp-s3` in every Ray
# container (the submitter only submits: it gets the Ray token alone).
# The store commits a scene by writing its scene.json last, so a reader never sees half a
# scene, and the checkpoint is fetched once per pod into Ray's node-local cache. Nothing is
# mounted: the pods share no disk.
#
# GPUs, tasks and the token as in rayjob-nuscenes.yaml (cluster/README.md): `--workers auto`,
# each per-scene task declaring 1 CPU and its memory; RAY_AUTH_MODE=token and RAY_AUTH_TOKEN
# from the Secret `logosp-ray-token` in every Ray container and in the submitter. Images:
# ${LOGOSP_IMAGE} and ${LOGOSP_IMAGE}-cuda; they install ray==2.61.0, as rayVersion below.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: logosp-nuscenes-s3
spec:
  entrypoint: >-
    python /opt/logosp/jobs/nuscenes.py --root s3://${LOGOSP_BUCKET}/nuscenes
    --out s3://${LOGOSP_BUCKET}/runs/nuscenes
    --weights s3://${LOGOSP_BUCKET}/models/dinov2_vits14_pretrain.pth --device cuda --gpu
    --train-workers 1
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  # A failed job keeps its cluster for an hour (failures.json is in the bucket).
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
                - name: AWS_ACCESS_KEY_ID
                  valueFrom: {secretKeyRef: {name: logosp-s3, key: AWS_ACCESS_KEY_ID}}
                - name: AWS_SECRET_ACCESS_KEY
                  valueFrom: {secretKeyRef: {name: logosp-s3, key: AWS_SECRET_ACCESS_KEY}}
                - name: AWS_REGION
                  valueFrom: {secretKeyRef: {name: logosp-s3, key: AWS_REGION}}
                - name: AWS_ENDPOINT_URL
                  valueFrom: {secretKeyRef: {name: logosp-s3, key: AWS_ENDPOINT_URL, optional: true}}
              resources:
                requests: {cpu: "2", memory: 8Gi}
                limits: {cpu: "2", memory: 8Gi}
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
                  - name: AWS_ACCESS_KEY_ID
                    valueFrom: {secretKeyRef: {name: logosp-s3, key: AWS_ACCESS_KEY_ID}}
                  - name: AWS_SECRET_ACCESS_KEY
                    valueFrom: {secretKeyRef: {name: logosp-s3, key: AWS_SECRET_ACCESS_KEY}}
                  - name: AWS_REGION
                    valueFrom: {secretKeyRef: {name: logosp-s3, key: AWS_REGION}}
                  - name: AWS_ENDPOINT_URL
                    valueFrom: {secretKeyRef: {name: logosp-s3, key: AWS_ENDPOINT_URL, optional: true}}
                resources:
                  requests: {cpu: "8", memory: 32Gi}
                  limits: {cpu: "8", memory: 32Gi}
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
                  - name: AWS_ACCESS_KEY_ID
                    valueFrom: {secretKeyRef: {name: logosp-s3, key: AWS_ACCESS_KEY_ID}}
                  - name: AWS_SECRET_ACCESS_KEY
                    valueFrom: {secretKeyRef: {name: logosp-s3, key: AWS_SECRET_ACCESS_KEY}}
                  - name: AWS_REGION
                    valueFrom: {secretKeyRef: {name: logosp-s3, key: AWS_REGION}}
                  - name: AWS_ENDPOINT_URL
                    valueFrom: {secretKeyRef: {name: logosp-s3, key: AWS_ENDPOINT_URL, optional: true}}
                resources:
                  requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
                  limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
