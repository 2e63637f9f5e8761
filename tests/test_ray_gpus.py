"""GPUs on a Ray cluster: the learner and the reward model ask Ray for their GPU share when
they compute on CUDA, env workers only with ``worker_gpus``, and Ray then gives each its GPU.

The cluster here is a private Ray that declares one GPU (``ray.init(num_gpus=1)``): Ray
does its accounting and sets CUDA_VISIBLE_DEVICES whether or not the card exists, which is
all placement decides. The roles spawned are probes, not the real roles (those would look
for the card with torch).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import pytest

from prefdist.core.calls import gather
from prefdist.runtime.placement import Kind, NotEnoughCapacity, RayPlacement, start_local_ray

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def one_gpu_cluster() -> Iterator[Any]:
    if ray.is_initialized():
        ray.shutdown()
    start_local_ray(num_cpus=2, num_gpus=1)
    try:
        yield ray
    finally:
        ray.shutdown()


def probe_class() -> type:
    """A role that says what its process is given: Ray's GPU ids and the CUDA devices it
    may see. Defined in a function, so Ray ships the class by value (an actor cannot import
    a test module)."""

    class Probe:
        def given(self) -> tuple[list[Any], str | None]:
            import ray as ray_in_actor

            return (list(ray_in_actor.get_gpu_ids()), os.environ.get("CUDA_VISIBLE_DEVICES"))

    return Probe


Probe = probe_class()


def test_roles_on_cuda_get_their_gpu_share_and_workers_none(one_gpu_cluster: Any) -> None:
    placement = RayPlacement(worker_cpus=0.5)
    try:
        devices = placement.place_devices("auto", "auto", "auto")
        assert (devices.learner, devices.reward, devices.worker) == ("cuda", "cuda", "cpu")
        placement.check_capacity(workers=2)
        with pytest.raises(NotEnoughCapacity, match=r"^the learner \+ the reward model \+ 1 "
                                                    r"render workers x 0.5 GPU need 1.5 GPUs"):
            placement.check_capacity(workers=2, render_workers=1, render_gpus=0.5)
        learner = placement.spawn(Kind.LEARNER, Probe)
        reward = placement.spawn(Kind.REWARD_MODEL, Probe)
        worker = placement.spawn(Kind.WORKER, Probe)
        (learner_gpus, learner_visible), (reward_gpus, _), (worker_gpus, worker_visible) = gather(
            [h.call(Probe.given) for h in (learner, reward, worker)])
        # Both halves of the one GPU; the env worker asked for none, and Ray hides the GPU.
        assert len(learner_gpus) == 1 and len(reward_gpus) == 1
        assert learner_visible == str(learner_gpus[0])
        assert worker_gpus == [] and not worker_visible
        assert ray.available_resources().get("GPU", 0.0) == pytest.approx(0.0)
    finally:
        placement.shutdown()


def test_env_workers_with_a_gpu_share_get_one(one_gpu_cluster: Any) -> None:
    placement = RayPlacement(worker_cpus=0.5, worker_gpus=0.25)
    try:
        assert placement.place_devices("cpu", "cpu", "auto").worker == "cuda"
        placement.check_capacity(workers=4)
        with pytest.raises(NotEnoughCapacity, match=r"^5 env workers x 0.25 GPU need 1.25 GPUs"):
            placement.check_capacity(workers=5)
        handle = placement.spawn(Kind.WORKER, Probe)
        gpus, visible = gather([handle.call(Probe.given)])[0]
        assert len(gpus) == 1 and visible == str(gpus[0])
    finally:
        placement.shutdown()
