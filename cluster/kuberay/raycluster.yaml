# KubeRay RayCluster for logosp on a shared disk. Create the volume claim (pvc.yaml) and the
# Ray token Secret first (cluster/README.md), then
#
#   envsubst '$LOGOSP_IMAGE' < cluster/kuberay/raycluster.yaml | kubectl apply -f -
#
# and submit any dataset job to its dashboard (port-forward 8265, with RAY_AUTH_TOKEN set to
# the Secret's token), e.g.
#
#   ray job submit --address http://127.0.0.1:8265 -- python /opt/logosp/jobs/scannet.py --root /data/scannet --out /data/runs/scannet --weights /data/models/dinov2_vits14_pretrain.pth --device cuda --gpu --train-workers 1
#
# Shared file system: the PVC `logosp-data` (pvc.yaml, ReadWriteMany) is mounted at /data on
# every pod: datasets, the DINOv2 checkpoint (/data/models/; nothing is downloaded) and job
# outputs (/data/runs/<dataset>). Paths are absolute: under `ray job submit` a relative one is
# refused. The gpu group runs feature extraction (`--device cuda`) and Ray Train (`--gpu`);
# the cpu group the per-scene stages. `--workers auto` (the default) keeps twice the tasks the
# cluster's CPUs fit in flight, so the autoscaler sees the queue and adds cpu pods up to
# maxReplicas. Each per-scene task asks for 1 CPU and its memory (1 GiB to read a scene, about
# 2 kB per point for superpoints, 9 kB per point plus the ViT's batch for features): 4 GiB per
# CPU below leaves room for scenes of over a million points.
# Token: RAY_AUTH_MODE=token and RAY_AUTH_TOKEN from the Secret `logosp-ray-token` in every
# Ray container. Images: ${LOGOSP_IMAGE} (CPU) and ${LOGOSP_IMAGE}-cuda, built and pushed
# as cluster/README.md says; they install ray==2.61.0 (docker/Dockerfile.*), as rayVersion.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: logosp
spec:
  rayVersion: "2.61.0"
  enableInTreeAutoscaling: true
  headGroupSpec:
    rayStartParams:
      dashboard-host: "0.0.0.0"
      num-cpus: "0"          # the head schedules, workers compute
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
              limits: {cpu: "4", memory: 16Gi}
            ports:
              - {containerPort: 6379, name: gcs}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            volumeMounts:
              - {name: data, mountPath: /data}
        volumes:
          - name: data
            persistentVolumeClaim: {claimName: logosp-data}
  workerGroupSpecs:
    - groupName: cpu
      replicas: 2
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
              volumeMounts:
                - {name: data, mountPath: /data}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: logosp-data}
    - groupName: gpu
      replicas: 1
      minReplicas: 0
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
              volumeMounts:
                - {name: data, mountPath: /data}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: logosp-data}
