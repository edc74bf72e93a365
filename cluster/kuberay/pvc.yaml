# The shared disk of the shared-disk manifests (raycluster.yaml, rayjob-nuscenes.yaml): one
# ReadWriteMany volume mounted at /data on every pod, holding the datasets, the DINOv2
# checkpoint (/data/models/) and the job outputs (/data/runs/). Every worker reads and writes
# the scene store there, so it must be one file system seen by all pods (NFS, EFS,
# Filestore, CephFS, Azure Files), not a per-node disk: a job checks this before its first
# stage and names a pod that does not see it. ${LOGOSP_STORAGE_CLASS} is a storage class of
# your cluster that provisions ReadWriteMany volumes (cluster/README.md).
#
#   envsubst '$LOGOSP_STORAGE_CLASS' < cluster/kuberay/pvc.yaml | kubectl apply -f -
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: logosp-data
spec:
  accessModes: [ReadWriteMany]
  storageClassName: ${LOGOSP_STORAGE_CLASS}
  resources:
    requests:
      storage: 2Ti
