# KubeRay RayCluster for logosp: `kubectl apply -f cluster/kuberay/raycluster.yaml`, then
# submit any dataset job to its dashboard (port-forward 8265), e.g.
#
#   ray job submit --address http://127.0.0.1:8265 -- python /opt/logosp/jobs/scannet.py --root /data/scannet --out /data/runs/scannet --weights /data/models/dinov2_vits14_pretrain.pth --device cuda --gpu --workers 8 --train-workers 1
#
# Shared file system: the PVC `logosp-data` (ReadWriteMany) is mounted at /data on every
# pod: datasets, the DINOv2 checkpoint (/data/models/; nothing is downloaded) and job
# outputs (/data/runs/<dataset>). The gpu group runs feature extraction (`--device cuda`)
# and Ray Train (`--gpu`); the cpu group the per-scene stages. The images install
# ray==2.61.0 (docker/Dockerfile.*), the same as rayVersion below.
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
            image: logosp:cpu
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
              image: logosp:cpu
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
              image: logosp:cuda
              resources:
                requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
                limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
              volumeMounts:
                - {name: data, mountPath: /data}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: logosp-data}
