"""Where roles run: in this process, or as Ray actors. The only place that knows which.

A placement turns a role class into a handle; ``handle.call(method, *args)`` returns a
future and ``placement.get(futures)`` waits for results. The run's driver is written once
against handles, so the same role classes and the same loop serve both placements
(invariant 2 of DESIGN.md).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol


class Handle(Protocol):
    def call(self, method: str, *args: Any) -> Any: ...


class Placement(Protocol):
    name: str

    def spawn(self, role: type, *args: Any, kind: str = "role", **kwargs: Any) -> Handle: ...

    def get(self, futures: Sequence[Any]) -> list[Any]: ...

    def shutdown(self) -> None: ...


class WorkerLost(RuntimeError):
    """A role's process died; its handle restarts it (Ray) and the caller should retry."""


# -- one process ----------------------------------------------------------------------------
@dataclass
class _Done:
    value: Any = None
    error: BaseException | None = None


class LocalHandle:
    def __init__(self, obj: Any) -> None:
        self.obj = obj

    def call(self, method: str, *args: Any) -> _Done:
        # Errors surface at get(), as they would from a remote call.
        try:
            return _Done(getattr(self.obj, method)(*args))
        except Exception as e:
            return _Done(error=e)


class LocalPlacement:
    """Every role an ordinary object in this process; calls run immediately, in order."""

    name = "local"

    def spawn(self, role: type, *args: Any, kind: str = "role", **kwargs: Any) -> LocalHandle:
        return LocalHandle(role(*args, **kwargs))

    def get(self, futures: Sequence[_Done]) -> list[Any]:
        for f in futures:
            if f.error is not None:
                raise f.error
        return [f.value for f in futures]

    def shutdown(self) -> None:
        pass


# -- Ray -------------------------------------------------------------------------------------
class RayHandle:
    def __init__(self, actor: Any) -> None:
        self.actor = actor

    def call(self, method: str, *args: Any) -> Any:
        return getattr(self.actor, method).remote(*args)


class RayPlacement:
    """Roles as Ray actors. Env workers are restarted by Ray when their process dies (the
    driver re-sends current weights and retries); the learner and reward model sit on the
    driver's node. ``address`` is None (start a local Ray), "auto", HOST:PORT or ray://..."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None,
                 worker_cpus: float = 1.0) -> None:
        import ray

        self._ray = ray
        self.worker_cpus = worker_cpus
        if not ray.is_initialized():
            try:
                if address is None:
                    ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False,
                             log_to_driver=False, configure_logging=False)
                else:
                    ray.init(address=address, log_to_driver=False, configure_logging=False)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise ConnectionError(
                    f"cannot reach a Ray cluster at {address!r}: {e}. Start one with "
                    "`ray start --head` (or `ray up`), or leave out --address for a local run"
                ) from None
        self.owned = address is None

    def spawn(self, role: type, *args: Any, kind: str = "role", **kwargs: Any) -> RayHandle:
        ray = self._ray
        if kind == "worker":
            total = ray.cluster_resources().get("CPU", 0.0)
            if self.worker_cpus > total:
                raise ValueError(
                    f"an env worker asks for {self.worker_cpus} CPU but the Ray cluster has "
                    f"{total:g}; lower worker_cpus"
                )
            options = {"num_cpus": self.worker_cpus, "max_restarts": -1,
                       "max_task_retries": 0}
        else:
            # Learner and reward model: concurrency so the reward model can fit on its own
            # thread while it answers calls; no CPU reservation, they share the driver's.
            options = {"num_cpus": 0, "max_concurrency": 4}
        actor_cls = ray.remote(role).options(**options)
        return RayHandle(actor_cls.remote(*args, **kwargs))

    def get(self, futures: Sequence[Any]) -> list[Any]:
        try:
            return list(self._ray.get(list(futures)))
        except self._ray.exceptions.RayActorError as e:
            raise WorkerLost(str(e).splitlines()[0]) from None

    def check_capacity(self, workers: int) -> None:
        """Rollouts are gathered synchronously, so a worker Ray cannot place would stall
        the run: refuse up front, naming the shortfall."""
        total = self._ray.cluster_resources().get("CPU", 0.0)
        if workers * self.worker_cpus > total:
            raise ValueError(
                f"{workers} env workers x {self.worker_cpus:g} CPU need "
                f"{workers * self.worker_cpus:g} CPUs but the Ray cluster has {total:g}: "
                "use fewer workers (--set workers=N) or less CPU each (--set worker_cpus=0.5)"
            )

    def shutdown(self) -> None:
        if self.owned and self._ray.is_initialized():
            self._ray.shutdown()
