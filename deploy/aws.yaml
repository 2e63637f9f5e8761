# prefdist on AWS:  ray up deploy/aws.yaml   (deploy/README.md: submit, watch, label, ray down)
#
# Ray 2.61.0 here, in the image and on the machine you run `ray` from. tests/test_deploy.py
# checks this file against that Ray's schema and defaults.
#
# The head node runs the run's driver (`ray job submit` puts it there) and what is pinned to
# it: the learner, the reward model with the label store, the run directory and the gRPC
# labeling services. It has a GPU, which the learner and the reward model compute on (half
# each, their default learner_device/reward_device "auto" and role_gpus 0.5). CPU workers
# step the envs; GPU workers are for what asks for a GPU beyond the head's: render workers
# (render_gpus), env workers with worker_gpus, a learner when the head's GPU is taken.
cluster_name: prefdist

# Worker nodes at most, of all types together.
max_workers: 6
upscaling_speed: 1.0
idle_timeout_minutes: 10

# Every node runs its commands in this container. REPLACE the image with the one built from
# deploy/Dockerfile and pushed where the nodes can pull it, e.g.
# 123456789012.dkr.ecr.us-west-2.amazonaws.com/prefdist:0.1.0 (see deploy/README.md).
docker:
  image: prefdist:0.1.0
  container_name: prefdist
  pull_before_run: true
  # Run directories on the head host's disk, so that they outlive the container.
  head_run_options:
    - --volume /var/lib/prefdist/runs:/runs

provider:
  type: aws
  region: us-west-2
  # Nodes start in the first zone that has capacity.
  availability_zone: us-west-2a,us-west-2b,us-west-2c
  # `ray down` stops the nodes rather than terminating them (the head keeps its disk, and
  # so its runs, until you terminate it); false terminates them.
  cache_stopped_nodes: true
  # No extra inbound rules: Ray's security group lets in SSH (22) from anywhere and all
  # traffic between the cluster's nodes, nothing else. The dashboard (8265), the labeling
  # services (50051) and the web labeler (8080) are reached through SSH tunnels. To serve
  # labelers over TLS instead, open 50051 to their addresses only (deploy/README.md).

auth:
  ssh_user: ubuntu
  # Ray makes a key pair (~/.ssh/ray-autoscaler_us-west-2.pem) unless you name your own:
  # ssh_private_key: ~/.ssh/my-key.pem   (and KeyName: my-key in each node_config)

available_node_types:
  head:
    # g5.2xlarge: 8 vCPUs, 32 GiB, one NVIDIA A10G (24 GB), which the learner and the reward
    # model share. Of the CPUs, Ray offers its tasks 4, so that env and render workers
    # placed here leave the rest to the driver, the learner and the reward model (which take
    # no Ray CPUs of their own). Ray would find the GPU from the instance type; it is named
    # here so that a run can count on it (a run refuses CUDA roles the cluster cannot hold).
    resources: {"CPU": 4, "GPU": 1}
    node_config:
      InstanceType: g5.2xlarge
      # No ImageId: Ray's default Deep Learning AMI (Ubuntu, with Docker and the NVIDIA
      # container runtime) for the region. To use another, set ImageId on every node type.
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 200
            VolumeType: gp3

  cpu_worker:
    # Env stepping: env workers are spread over the nodes. A run refuses to start if the
    # cluster has fewer CPUs than its workers ask for, so raise min_workers before a big one.
    min_workers: 1
    max_workers: 4
    # c6i.4xlarge: 16 vCPUs, 32 GiB; CPUs and memory found from the instance type.
    resources: {}
    node_config:
      InstanceType: c6i.4xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 100
            VolumeType: gp3
      # Env workers on a lost node are restarted elsewhere, so spot capacity will do:
      # InstanceMarketOptions:
      #   MarketType: spot

  gpu_worker:
    # What asks for a GPU beyond the head's: render workers (--set render_gpus=0.25), env
    # workers computing their rollouts on a GPU (--set worker_gpus=0.25 --set
    # worker_device=cuda), or a learner. A run counts only the GPUs of nodes that are up
    # when it starts: raise min_workers (and `ray up` again) before such a run.
    min_workers: 0
    max_workers: 2
    # g5.xlarge: 4 vCPUs, 16 GiB, one NVIDIA A10G; CPUs and memory found from the instance
    # type. (g4dn.xlarge, one T4, is cheaper; it has no bfloat16: use amp=fp16 there.)
    resources: {"GPU": 1}
    node_config:
      InstanceType: g5.xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 100
            VolumeType: gp3

head_node_type: head

# The image holds everything: nothing is copied or installed when nodes start. (Left out,
# these would be filled in from Ray's AWS defaults, which pip-install on every node.)
file_mounts: {}
cluster_synced_files: []
file_mounts_sync_continuously: false
rsync_exclude: []
rsync_filter: []
# Run on the host, before the container starts. To pull from a private ECR repository
# (the nodes then need an instance profile that allows it, see deploy/README.md):
#   - aws ecr get-login-password --region us-west-2 | docker login --username AWS --password-stdin 123456789012.dkr.ecr.us-west-2.amazonaws.com
initialization_commands: []
setup_commands: []
head_setup_commands: []
worker_setup_commands: []

head_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --head --port=6379 --object-manager-port=8076 --autoscaling-config=~/ray_bootstrap_config.yaml --dashboard-host=0.0.0.0

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
