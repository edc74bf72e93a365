# Ray autoscaler config for AWS, with the images named by ${LOGOSP_IMAGE} (cluster/README.md):
#
#   envsubst '$LOGOSP_IMAGE' < cluster/aws-autoscaler.yaml > /tmp/logosp-aws.yaml
#   ray up /tmp/logosp-aws.yaml
#
# then from this checkout (`ray up` shipped this machine's Ray token, ~/.ray/auth_token, to
# every node: auth_mode below)
#
#   ray job submit --address http://<head>:8265 --working-dir . -- python jobs/scannet.py --root /data/scannet --out /data/runs/scannet --weights /data/models/dinov2_vits14_pretrain.pth --device cuda --gpu --train-workers 1
#
# Paths are absolute: under `ray job submit` a relative one would name Ray's per-node copy of
# the working directory, and is refused. `--workers auto` (the default) keeps twice the tasks
# the cluster's CPUs fit in flight, so the autoscaler sees the queue and adds cpu workers;
# each per-scene task declares 1 CPU and its memory (cluster/README.md).
#
# Shared file system: an EFS file system (replace fs-XXXXXXXX) mounted at /data on every node
# by the setup commands; it holds the datasets, the DINOv2 checkpoint (/data/models/, nothing
# is downloaded) and the job outputs (/data/runs/<dataset>), which every worker reads and
# writes (the job checks that every node sees it before its first stage). GPU workers (g5)
# run DINOv2 feature extraction (`--device cuda`) and Ray Train (`--gpu`); CPU workers the
# per-scene stages. Both images install ray==2.61.0 (docker/Dockerfile.*): the head and
# workers run the same Ray.
cluster_name: logosp
auth_mode: token
max_workers: 8
upscaling_speed: 1.0
idle_timeout_minutes: 10

docker:
  image: ${LOGOSP_IMAGE}          # docker/Dockerfile.cpu, pushed (cluster/README.md)
  worker_image: ${LOGOSP_IMAGE}
  container_name: logosp
  pull_before_run: true
  run_options: ["--volume /data:/data"]

provider:
  type: aws
  region: us-west-2
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    resources: {}
    node_config:
      InstanceType: m6i.2xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200}
  cpu_worker:
    min_workers: 0
    max_workers: 6
    resources: {}
    node_config:
      InstanceType: c6i.4xlarge   # superpoints, scene preparation, sparse graph
  gpu_worker:
    min_workers: 1
    max_workers: 2
    resources: {"GPU": 1}
    node_config:
      InstanceType: g5.2xlarge    # DINOv2 features, Ray Train
    docker:
      worker_image: ${LOGOSP_IMAGE}-cuda
      worker_run_options: ["--gpus all"]

head_node_type: head

file_mounts: {}
initialization_commands:
  # Mount the shared EFS file system at /data on the host (the containers see it via
  # run_options) before Docker starts.
  - sudo mkdir -p /data
  - mountpoint -q /data || sudo mount -t nfs4 -o nfsvers=4.1 fs-XXXXXXXX.efs.us-west-2.amazonaws.com:/ /data
setup_commands: []
head_start_ray_commands:
  - ray stop
  - ray start --head --port=6379 --dashboard-host=0.0.0.0 --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379
