# Ray autoscaler config: `ray up cluster/aws-autoscaler.yaml`, then
#   ray job submit --address http://<head>:8265 --working-dir . -- python jobs/scannet.py --root /data/scannet
cluster_name: logosp
max_workers: 8
upscaling_speed: 1.0
idle_timeout_minutes: 10

docker:
  image: logosp:cpu          # built from docker/Dockerfile.cpu and pushed to your registry
  worker_image: logosp:cuda  # GPU workers for DINOv2 features and training
  container_name: logosp
  pull_before_run: true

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
      InstanceType: c6i.4xlarge   # superpoints, projection, sparse graph
  gpu_worker:
    min_workers: 0
    max_workers: 2
    resources: {}
    node_config:
      InstanceType: g5.2xlarge    # DINOv2 features, Ray Train

head_node_type: head

file_mounts: {}
setup_commands: []
head_start_ray_commands:
  - ray stop
  - ray start --head --port=6379 --dashboard-host=0.0.0.0 --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379
