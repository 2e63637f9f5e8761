# prefdist on machines you already have (Ray's local provider):  ray up deploy/local.yaml
#
# REPLACE head_ip, worker_ips and auth below with your machines (192.0.2.x are placeholder
# addresses from the documentation range). Each machine needs Docker (usable by ssh_user
# without sudo) and, where it has a GPU, the NVIDIA container toolkit; the machines must
# reach each other on all ports, and should not be reachable from untrusted networks (Ray's
# own ports have no authentication). Ray 2.61.0 here, in the image and on the machine you
# run `ray` from; tests/test_deploy.py checks this file against that Ray's schema.
#
# The head runs the run's driver and what is pinned to it (learner, reward model, label
# store, run directory, gRPC labeling services): make it the machine with the GPU, which
# the learner and the reward model compute on (learner_device/reward_device "auto") and
# where render workers draw clips. Each worker machine joins with all its CPUs and GPUs.
cluster_name: prefdist-local

provider:
  type: local
  head_ip: 192.0.2.10
  worker_ips:
    - 192.0.2.11
    - 192.0.2.12

auth:
  ssh_user: REPLACE-ME
  ssh_private_key: ~/.ssh/id_ed25519

# The same image as on AWS (built from deploy/Dockerfile). pull_before_run false: a node
# uses the image it already has (built there or `docker load`ed) and pulls it only if not.
docker:
  image: prefdist:0.1.0
  container_name: prefdist
  pull_before_run: false
  # Run directories on the head machine's disk, so that they outlive the container.
  head_run_options:
    - --volume /var/lib/prefdist/runs:/runs

# Every listed worker joins and stays; nothing is scaled.
idle_timeout_minutes: 5

# The image holds everything: nothing is copied or installed when nodes start.
file_mounts: {}
cluster_synced_files: []
file_mounts_sync_continuously: false
rsync_exclude: []
rsync_filter: []
initialization_commands: []
setup_commands: []
head_setup_commands: []
worker_setup_commands: []

# The dashboard stays on the head's localhost (no cloud firewall here): reach it with
# `ray dashboard deploy/local.yaml`, which tunnels to it over SSH.
# The head runs Ray's v1 autoscaler: with this provider the v2 one (the default since Ray
# 2.50, which `ray up` asks for by exporting RAY_enable_autoscaler_v2=1) never records the
# head as running and starts only one of two workers (deploy/netns_cluster.py showed it).
head_start_ray_commands:
  - ray stop
  - ulimit -n 65536; RAY_enable_autoscaler_v2=0 ray start --head --port=6379 --object-manager-port=8076 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
