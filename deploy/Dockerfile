# The prefdist image: what every node of a `ray up` cluster runs in (deploy/aws.yaml,
# deploy/local.yaml). Build it from the repository root, which is the build context:
#
#   docker build -f deploy/Dockerfile -t prefdist:0.1.0 .
#
# torch comes from PyPI by default (its Linux x86-64 wheel is a CUDA build, which also runs
# on CPU-only nodes). For another build, name one of PyTorch's own indexes:
#
#   docker build -f deploy/Dockerfile --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cpu -t prefdist:0.1.0 .
#   docker build -f deploy/Dockerfile --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu126 -t prefdist:0.1.0 .
#
# The first is CPU only and much smaller, for clusters without GPUs. The second is the CUDA
# image for GPU nodes (the learner and the reward model compute on CUDA where a node has a
# GPU, see deploy/README.md): pick a CUDA version that torch 2.13.0 is built for and that
# the nodes' NVIDIA driver supports. deploy/check_torch.py fails the build if torch is not
# the build the index is for (a CUDA index that gave a CPU-only torch, or the reverse).
#
# The versions here are checked by tests/test_deploy.py: Python within pyproject.toml's
# requires-python, torch as in the README, Ray as installed where the tests run (the
# cluster configs are validated against that Ray's schema) and within pyproject.toml's range.
# The Ray on the machine you run `ray up` / `ray job submit` from must be the same version.

# Debian 12, the release this project's CI runs on: its package names below are the ones
# prefdist's renderer asks for (prefdist/render/gl.py).
FROM python:3.11-slim-bookworm

# Headless rendering of clips (prefdist.render): EGL (libegl1 is the GL vendor-neutral
# dispatch library; on GPU nodes the NVIDIA container runtime adds NVIDIA's EGL driver, and
# elsewhere Mesa's, libegl-mesa0 with the libgl1-mesa-dri drivers, draws on the CPU) and
# OSMesa (libosmesa6, pure software) as the fallback.
# For `ray up` in a container: ssh and rsync (the head's autoscaler reaches the workers with
# them, and `ray rsync-up/-down` copies through them), tmux for `ray attach --tmux` and
# `ray exec --tmux`, procps for looking around.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        libegl1 libgl1 libgles2 libegl-mesa0 libgl1-mesa-dri \
        libosmesa6 \
        openssh-client rsync tmux procps ca-certificates \
    && rm -rf /var/lib/apt/lists/*

# The NVIDIA container runtime (which `ray up` turns on where it finds it with a GPU) mounts
# the driver's libraries only for the capabilities asked for here: "graphics" brings its
# EGL, so that clips are drawn on the GPU.
ENV NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# MuJoCo renders with EGL (the GPU's where the container sees one, else Mesa's software
# EGL): set here so that no process probes for a backend. Leave PYOPENGL_PLATFORM unset:
# MuJoCo sets it to match MUJOCO_GL, and refuses to start its EGL context if it says
# otherwise. With MUJOCO_GL=osmesa (e.g. `docker run -e MUJOCO_GL=osmesa`), OSMesa is used.
ENV MUJOCO_GL=egl

# torch first, from the chosen index, so that installing prefdist finds it satisfied; then
# the check that it is the CPU or CUDA build asked for (it prints which).
ARG TORCH_INDEX=
COPY deploy/check_torch.py /tmp/check_torch.py
RUN pip install ${TORCH_INDEX:+--index-url "$TORCH_INDEX"} torch==2.13.0 \
    && python /tmp/check_torch.py 2.13.0

# prefdist's dependencies (read from pyproject.toml) in a layer of their own, so that a code
# change rebuilds only the layers below; Ray with the "default" extra for the dashboard and
# `ray job submit`; boto3 for the autoscaler on AWS.
ARG RAY_VERSION=2.61.0
COPY pyproject.toml /tmp/prefdist/pyproject.toml
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('/tmp/prefdist/pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/prefdist/requirements.txt \
    && pip install -r /tmp/prefdist/requirements.txt "ray[default]==${RAY_VERSION}" boto3 \
    && rm -rf /tmp/prefdist

# The project itself (the checkout: tools/labeler/ comes along, for serving the web
# labeler from the head node).
COPY . /opt/prefdist
RUN pip install --no-deps /opt/prefdist \
    && pip check \
    && python -c "import ray; assert ray.__version__ == '${RAY_VERSION}', ray.__version__" \
    && prefdist presets > /dev/null \
    && python -c "from prefdist.render.gl import probe; results = [probe(b) for b in ('egl', 'osmesa')]; print(*results, sep='\n'); assert all(r.ok for r in results)"

# Run directories: the cluster configs mount the head host's /var/lib/prefdist/runs here, so
# that runs outlive the container (pass --run-dir /runs/NAME).
RUN mkdir -p /runs
WORKDIR /root
CMD ["bash"]
