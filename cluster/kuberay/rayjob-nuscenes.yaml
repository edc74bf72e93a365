# KubeRay RayJob: runs the nuScenes pipeline on a cluster created for the job and torn down
# after it. `kubectl apply -f cluster/kuberay/rayjob-nuscenes.yaml`.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: logosp-nuscenes
spec:
  entrypoint: python /opt/logosp/jobs/nuscenes.py --root /data/nuscenes --out /data/runs/nuscenes
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams: {dashboard-host: "0.0.0.0", num-cpus: "0"}
      template:
        spec:
          containers:
            - name: ray-head
              image: logosp:cpu
              resources: {requests: {cpu: "2", memory: 8Gi}}
              volumeMounts: [{name: data, mountPath: /data}]
          volumes: [{name: data, persistentVolumeClaim: {claimName: logosp-data}}]
    workerGroupSpecs:
      - groupName: cpu
        replicas: 4
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: logosp:cpu
                resources: {requests: {cpu: "8", memory: 32Gi}}
                volumeMounts: [{name: data, mountPath: /data}]
            volumes: [{name: data, persistentVolumeClaim: {claimName: logosp-data}}]
      - groupName: gpu
        replicas: 1
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: logosp:cuda
                resources: {requests: {cpu: "8", memory: 48Gi}, limits: {nvidia.com/gpu: "1"}}
                volumeMounts: [{name: data, mountPath: /data}]
            volumes: [{name: data, persistentVolumeClaim: {claimName: logosp-data}}]
