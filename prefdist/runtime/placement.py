"""Where roles run: in this process, or as Ray actors. The only place that knows which.

A placement turns a role class into a typed handle (:mod:`prefdist.core.calls`):
``handle.call(Role.method, *args)`` returns a future, and :func:`prefdist.core.calls.gather`
waits for many. The run is wired once against handles, so the same role classes and the
same loop serve both placements (invariant 2 of DESIGN.md).
"""

from __future__ import annotations

import enum
import math
import os
import socket
import sys
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Concatenate, ParamSpec, Protocol, TypeVar

from prefdist.core.calls import Future, Handle, LocalHandle, WorkerLost
from prefdist.core.devices import DeviceUnavailable, parse_device, resolve_device

T = TypeVar("T")
R = TypeVar("R")
P = ParamSpec("P")

__all__ = ["ClusterUnreachable", "DeviceUnavailable", "Devices", "Kind", "LocalPlacement",
           "NotEnoughCapacity", "Placement", "RayPlacement", "WorkerLost", "cluster_devices",
           "current_node", "local_devices"]


class Kind(enum.Enum):
    """What a spawned role is, which decides how a placement runs it."""

    WORKER = "worker"  # an env worker: spread over nodes, restarted when lost
    RENDER = "render"  # a render worker: spread, on GPU nodes with a GPU share, restarted
    ROLE = "role"  # any other role: on the driver's node, never restarted
    # The learner: as ROLE; computing on CUDA, with a GPU share, on a GPU node (the
    # driver's if it has one).
    LEARNER = "learner"
    # The reward model: as ROLE (it holds the label store of the run directory, on the
    # driver's node); computing on CUDA, with a GPU share of the driver's node.
    REWARD_MODEL = "reward_model"


@dataclass(frozen=True)
class Devices:
    """Where a run's roles compute, as each role's own process then resolves it
    (:func:`prefdist.core.devices.resolve_device`): ``cpu``, ``cuda`` or ``cuda:N``."""

    learner: str = "cpu"
    reward: str = "cpu"
    worker: str = "cpu"

    @property
    def gpu_roles(self) -> list[str]:
        return [name for name, device in (("learner", self.learner), ("reward", self.reward))
                if device.startswith("cuda")]


class Placement(Protocol):
    name: str

    def spawn(self, kind: Kind, role: Callable[P, T], *args: P.args,
              **kwargs: P.kwargs) -> Handle[T]: ...

    def share(self, value: T) -> T: ...

    def place_devices(self, learner: str, reward: str | None, worker: str,
                      other_gpus: float = 0.0) -> Devices: ...

    def check_capacity(self, workers: int, render_workers: int = 0,
                       render_gpus: float = 0.0) -> None: ...

    def shutdown(self) -> None: ...


class ClusterUnreachable(ConnectionError):
    """No Ray cluster answers at the address given. Raised before anything is started."""


class NotEnoughCapacity(ValueError):
    """The Ray cluster has fewer CPUs (or GPUs) than the run's roles ask for."""


def local_devices(learner: str, reward: str | None, worker: str) -> Devices:
    """Every role in this process: each setting resolved here (``auto``: CUDA where torch
    sees a GPU). ``reward`` None: no reward model. Raises DeviceUnavailable naming the
    setting that asks for a GPU this machine lacks."""
    return Devices(learner=str(resolve_device(learner, "learner_device")),
                   reward=str(resolve_device(reward, "reward_device")) if reward else "cpu",
                   worker=str(resolve_device(worker, "worker_device")))


def _ray_role_device(setting: str, value: str, gpus: float, need: float, where: str,
                     spare: float = math.inf) -> str:
    value = parse_device(value, setting)
    if value == "cpu":
        return "cpu"
    if value not in ("auto", "cuda", "cuda:0"):
        raise DeviceUnavailable(f"{setting}={value}: under Ray each role sees only the GPU "
                                f"Ray gives it; set {setting}=cuda (or auto)")
    # auto takes a GPU only if one is left over; an explicit cuda is counted against the
    # cluster's GPUs in check_capacity.
    if gpus + 1e-9 >= need and (value != "auto" or spare + 1e-9 >= need):
        return "cuda"
    if value == "auto":
        return "cpu"
    raise NotEnoughCapacity(f"{setting}={value} needs {need:g} GPU on {where}, but it has "
                            f"{gpus:g}: add a GPU node (see deploy/README.md), or set "
                            f"{setting}=cpu (or auto)")


def cluster_devices(learner: str, reward: str | None, worker: str, *,
                    node_gpus: Sequence[float], driver_gpus: float, role_gpus: float,
                    worker_gpus: float, other_gpus: float = 0.0) -> Devices:
    """Where the roles compute on a Ray cluster whose live nodes have ``node_gpus`` GPUs
    (``driver_gpus`` of them on the driver's node). ``auto`` means CUDA where a role can
    have its ``role_gpus`` share: the reward model on the driver's node (where the run
    directory is), the learner on any node, each only while the cluster's GPUs less
    ``other_gpus`` (what the env and render workers ask for) and the reward model's share
    leave it one; env workers only with a ``worker_gpus`` share (without one Ray hides the
    GPUs from their processes)."""
    largest = max(node_gpus, default=0.0)
    spare = sum(node_gpus) - other_gpus
    reward_device = "cpu"
    if reward:
        reward_device = _ray_role_device(
            "reward_device", reward, driver_gpus, role_gpus,
            "the driver's node (which holds the run directory)", spare)
        spare -= role_gpus if reward_device != "cpu" else 0.0
    devices = Devices(
        learner=_ray_role_device("learner_device", learner, largest, role_gpus,
                                 "a node of the Ray cluster", spare),
        reward=reward_device, worker="cpu")
    worker = parse_device(worker, "worker_device")
    if worker != "cpu":
        if not worker_gpus:
            if worker != "auto":
                raise DeviceUnavailable(f"worker_device={worker} under Ray needs a GPU share "
                                        "per env worker: set worker_gpus (e.g. 0.25), or "
                                        "worker_device=cpu")
        else:
            devices = Devices(devices.learner, devices.reward, _ray_role_device(
                "worker_device", worker, largest, worker_gpus, "a node of the Ray cluster"))
    return devices


def current_node() -> str:
    """The node this process runs on: its Ray node id in a process of a Ray session (so
    two nodes of one machine differ), else the host name."""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        return str(ray.get_runtime_context().get_node_id())
    return os.uname().nodename


# The Ray Client server's port, where a ray:// address leaves it out.
CLIENT_PORT = 10001


def split_address(address: str) -> tuple[str, int] | None:
    """(host, port) of a ``HOST:PORT`` or ``ray://HOST[:PORT]`` address; None for ``auto``
    and the like, which Ray resolves (and fails on) by itself."""
    client = address.startswith("ray://")
    rest = address[len("ray://"):] if client else address
    rest = rest.split("/", 1)[0]
    if rest.startswith("["):  # [IPv6]:PORT
        host, _, tail = rest[1:].partition("]")
        port_text = tail[1:] if tail.startswith(":") else ""
    elif rest.count(":") == 1:
        host, _, port_text = rest.partition(":")
    elif client and rest and ":" not in rest:
        host, port_text = rest, ""
    else:
        return None
    if not host:
        return None
    if not port_text:
        return (host, CLIENT_PORT) if client else None
    if not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise ClusterUnreachable(f"Ray address {address!r} has no valid port; give HOST:PORT "
                                 "(e.g. 10.0.0.5:6379), ray://HOST:10001 or auto")
    return host, int(port_text)


def check_reachable(address: str, timeout: float = 3.0) -> None:
    """Fail fast where nothing listens at ``address``: ``ray.init`` would retry for minutes
    (it logs and waits on an unreachable GCS rather than raising)."""
    target = split_address(address)
    if target is None:
        return
    host, port = target
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as e:
        reason = e.strerror or type(e).__name__
        flag = "--ray-client-server-port" if address.startswith("ray://") else "--port"
        raise ClusterUnreachable(
            f"cannot reach a Ray cluster at {address!r}: nothing answers at {host}:{port} "
            f"({reason}). Start one there with `ray start --head {flag}={port}` (or `ray up`), "
            "check the address, or leave out --address for a run on this machine"
        ) from None


def start_local_ray(**options: Any) -> None:
    """``ray.init`` of a private cluster on this machine, tried twice.

    Ray gives the raylet it starts a fixed 30 s to register with its GCS; on a loaded
    2-core machine that has run out (CI, 2026-12-18: "The current node timed out during
    startup"). The half-started node is shut down and started once more.
    """
    _init_twice("timed out during startup", include_dashboard=False, **options)


def join_ray(address: str) -> None:
    """``ray.init`` joining the cluster at ``address``, tried twice: through Ray Client
    (``ray://``) the cluster's proxier starts a server for each client, which on a loaded
    machine can die while starting (CI, 2026-12-18: "Initialization failure from server")."""
    _init_twice("Initialization failure from server", address=address)


def _init_twice(transient: str, **options: Any) -> None:
    """``ray.init(**options)``; once more after a failure whose message holds ``transient``."""
    import ray

    for attempt in (1, 2):
        try:
            ray.init(log_to_driver=False, configure_logging=False, **options)
            return
        except Exception as e:
            if attempt == 2 or transient not in str(e):
                raise
            ray.shutdown()


# -- one process ----------------------------------------------------------------------------
class LocalPlacement:
    """Every role an ordinary object in this process; calls run immediately, in order."""

    name = "local"

    def spawn(self, kind: Kind, role: Callable[P, T], *args: P.args,
              **kwargs: P.kwargs) -> Handle[T]:
        return LocalHandle(role(*args, **kwargs))

    def share(self, value: T) -> T:
        return value

    def place_devices(self, learner: str, reward: str | None, worker: str,
                      other_gpus: float = 0.0) -> Devices:
        """Each setting resolved in this process (:func:`local_devices`); ``other_gpus``
        (Ray's GPU asks of workers) means nothing here."""
        return local_devices(learner, reward, worker)

    def check_capacity(self, workers: int, render_workers: int = 0,
                       render_gpus: float = 0.0) -> None:
        """Nothing to check: every role is an object of this process."""

    def shutdown(self) -> None:
        pass


# -- Ray -------------------------------------------------------------------------------------
class RayFuture(Future[R]):
    """An actor call's object reference."""

    def __init__(self, ref: Any) -> None:
        self.ref = ref

    def done(self) -> bool:
        import ray

        ready, _ = ray.wait([self.ref], timeout=0)
        return bool(ready)

    @classmethod
    def wait_all(cls, futures: Sequence[Future[Any]]) -> list[Any]:
        import ray

        try:
            return list(ray.get([f.ref for f in futures]))  # type: ignore[attr-defined]
        except ray.exceptions.RayActorError as e:
            raise WorkerLost(str(e).splitlines()[0]) from None


class RayHandle(Handle[T]):
    def __init__(self, role: type[T], actor: Any) -> None:
        self.role = role
        self.actor = actor

    def call(self, method: Callable[Concatenate[T, P], R], *args: P.args,
             **kwargs: P.kwargs) -> Future[R]:
        return RayFuture(getattr(self.actor, self._method_name(method)).remote(*args, **kwargs))


# Ray inlines a constructor argument of up to 100 KiB (its max_direct_call_object_size) in
# the actor's creation task, which the GCS keeps and replays at every restart. A larger one
# goes to the object store instead, which Ray frees once the actor has first started (so a
# restart would fail: ray-project/ray#53727), and for which it logs an error-level line
# ("... has constructor arguments in the object store and max_restarts > 0") at every start.
# Below the limit by a margin for what Ray adds to the pickled bytes.
INLINE_ARGUMENT_BYTES = 90 * 1024


class _Deflated:
    """A constructor argument as zlib-compressed cloudpickle bytes. It unpickles as the
    value itself: the role receives exactly what was passed."""

    def __init__(self, blob: bytes) -> None:
        self.blob = blob

    def __reduce__(self) -> tuple[Callable[[bytes], Any], tuple[bytes]]:
        return _inflate, (self.blob,)


def _inflate(blob: bytes) -> Any:
    from ray import cloudpickle

    return cloudpickle.loads(zlib.decompress(blob))


def restartable_argument(value: Any, put: Callable[[Any], Any]) -> Any:
    """``value`` as a constructor argument of an actor Ray restarts, so that every restart
    finds it: as is where Ray inlines it; compressed where that makes it small enough to
    inline (an Atari worker's spaces and spec: their bounds are uniform arrays); else
    ``put(value)``, an object-store reference the caller must hold for the actor's life
    (Ray then logs its line about object-store arguments, true but taken care of)."""
    from ray import cloudpickle

    data = cloudpickle.dumps(value)
    if len(data) <= INLINE_ARGUMENT_BYTES:
        return value
    blob = zlib.compress(data)
    if len(blob) <= INLINE_ARGUMENT_BYTES:
        return _Deflated(blob)
    return put(value)


class RayPlacement:
    """Roles as Ray actors. Env workers are spread over the nodes (Ray's SPREAD) and
    restarted by Ray when their process or node dies, on whatever node then has room (the
    driver goes on without them meanwhile and re-sends current weights when they are back).
    Render workers are spread too; with a GPU share they land on GPU nodes. The learner and
    the reward model (which holds the label store and serves the gRPC services) are pinned
    to the driver's node, where the run directory is: with ``ray job submit`` or a driver
    started on the head, the head node. Computing on CUDA (:meth:`place_devices`), each asks
    for ``role_gpus`` of a GPU: the reward model's must be on the driver's node, the learner
    prefers the driver's node and otherwise goes to a GPU node. Env workers ask for
    ``worker_gpus`` each (none by default: Ray then hides the GPUs from them).

    ``address`` is None (start a local Ray), "auto", HOST:PORT or ray://...; where Ray is
    already initialised in this process, the placement joins that session whatever
    ``address`` says, and leaves it up at :meth:`shutdown`."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None,
                 worker_cpus: float = 1.0, render_gpus: float = 0.0, role_gpus: float = 0.5,
                 worker_gpus: float = 0.0) -> None:
        import ray

        self._ray = ray
        self.worker_cpus = worker_cpus
        self.render_gpus = render_gpus
        self.role_gpus = role_gpus
        self.worker_gpus = worker_gpus
        self.devices = Devices()  # until place_devices: every role on the CPU
        # Shut Ray down at the end only if this placement started it: a caller (a notebook,
        # a test) that initialised Ray itself keeps its session.
        self.owned = False
        if not ray.is_initialized():
            try:
                if address is None:
                    start_local_ray(num_cpus=num_cpus or os.cpu_count())
                else:
                    check_reachable(address)
                    join_ray(address)
            except ClusterUnreachable:
                raise
            except (ConnectionError, RuntimeError, ValueError) as e:
                detail = " ".join(str(e).split()).rstrip(".")
                raise ClusterUnreachable(
                    f"cannot reach a Ray cluster at {address!r}: {detail}. Start one with "
                    "`ray start --head` (or `ray up`), or leave out --address for a run on "
                    "this machine"
                ) from None
            self.owned = True
        self._actors: list[Any] = []
        # Restartable actors' constructor arguments too large to inline (see spawn).
        self._pinned: list[Any] = []

    def _pin(self, value: Any) -> Any:
        ref = self._ray.put(value)
        self._pinned.append(ref)
        return ref

    def spawn(self, kind: Kind, role: Callable[P, T], *args: P.args,
              **kwargs: P.kwargs) -> Handle[T]:
        ray = self._ray
        options: dict[str, Any]
        if kind is Kind.WORKER:
            self.check_capacity(workers=1)  # one Ray could never place would stall the run
            options = {"num_cpus": self.worker_cpus, "max_restarts": -1,
                       "max_task_retries": 0, "scheduling_strategy": "SPREAD"}
            if self.worker_gpus:
                options["num_gpus"] = self.worker_gpus
        elif kind is Kind.RENDER:
            # The CPU an env worker has, and the GPU share asked for (EGL then draws on the
            # card); restarted if its process dies (the clip it was drawing fails once and
            # is drawn again).
            options = {"num_cpus": self.worker_cpus, "num_gpus": self.render_gpus,
                       "max_restarts": -1, "max_task_retries": 0, "scheduling_strategy": "SPREAD"}
        else:
            # Learner and reward model: concurrency so the reward model can fit on its own
            # thread while it answers calls; no CPU reservation, they share the driver's,
            # on the driver's node (they read and write the run directory). Not restarted:
            # losing them stops the run, which resumes from its checkpoint.
            # On CUDA, the learner and the reward model ask for their GPU share (Ray then
            # shows each its GPU as cuda:0). The learner may leave the driver's node for a
            # GPU node; the reward model holds the run directory's label store and may not.
            from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

            gpu = ((kind is Kind.LEARNER and self.devices.learner != "cpu")
                   or (kind is Kind.REWARD_MODEL and self.devices.reward != "cpu"))
            options = {"num_cpus": 0, "max_concurrency": 4,
                       "scheduling_strategy": NodeAffinitySchedulingStrategy(
                           current_node(), soft=gpu and kind is Kind.LEARNER)}
            if gpu:
                options["num_gpus"] = self.role_gpus
        if options.get("max_restarts"):
            # A restart rebuilds the actor from its constructor arguments: inline them where
            # they fit, else hold them in the object store for as long as this placement
            # lives (restartable_argument).
            args = tuple(restartable_argument(a, self._pin)  # type: ignore[assignment]
                         for a in args)
            kwargs = {k: restartable_argument(v, self._pin)  # type: ignore[assignment]
                      for k, v in kwargs.items()}
        assert isinstance(role, type)
        actor = ray.remote(role).options(**options).remote(*args, **kwargs)
        self._actors.append(actor)
        return RayHandle(role, actor)

    def share(self, value: T) -> T:
        """``value`` in the object store, to pass to many calls: serialised and shipped to
        each node once, not once per call (Atari policy weights are 7.5 MB a round). Ray
        hands the value itself to the role it is passed to."""
        return self._ray.put(value)  # type: ignore[no-any-return]

    def place_devices(self, learner: str, reward: str | None, worker: str,
                      other_gpus: float = 0.0) -> Devices:
        """Where the roles compute on this cluster (:func:`cluster_devices`; ``other_gpus``:
        what the env and render workers ask for), remembered for :meth:`spawn` (GPU shares)
        and :meth:`check_capacity` (GPUs in all)."""
        nodes = [n for n in self._ray.nodes() if n.get("Alive")]
        here = current_node()
        self.devices = cluster_devices(
            learner, reward, worker,
            node_gpus=[float(n.get("Resources", {}).get("GPU", 0.0)) for n in nodes],
            driver_gpus=sum(float(n.get("Resources", {}).get("GPU", 0.0)) for n in nodes
                            if n.get("NodeID") == here),
            role_gpus=self.role_gpus, worker_gpus=self.worker_gpus, other_gpus=other_gpus)
        return self.devices

    def check_capacity(self, workers: int, render_workers: int = 0,
                       render_gpus: float = 0.0) -> None:
        """Rollouts are gathered synchronously, so a worker Ray cannot place would stall
        the run, as would a render worker the labelers wait on or a learner waiting for a
        GPU: refuse up front, naming the missing resource."""
        resources = self._ray.cluster_resources()
        total = resources.get("CPU", 0.0)
        gpus = resources.get("GPU", 0.0)
        if render_workers and render_gpus and render_workers * render_gpus > gpus + 1e-9:
            raise NotEnoughCapacity(
                f"{render_workers} render workers x {render_gpus:g} GPU need "
                f"{render_workers * render_gpus:g} GPUs but the Ray cluster has {gpus:g}: add a "
                "GPU node, or draw clips on CPUs (--set render_gpus=0), or use fewer render "
                "workers (--set render_workers=N)"
            )
        asks = [(f"{workers} env workers x {self.worker_gpus:g}", workers * self.worker_gpus)]
        asks += [(f"the {role} model" if role == "reward" else "the learner", self.role_gpus)
                 for role in self.devices.gpu_roles]
        asks += [(f"{render_workers} render workers x {render_gpus:g}",
                  render_workers * render_gpus)]
        asks = [(what, amount) for what, amount in asks if amount]
        need_gpus = sum(amount for _, amount in asks)
        if asks and need_gpus > gpus + 1e-9:
            raise NotEnoughCapacity(
                f"{' + '.join(what for what, _ in asks)} GPU need {need_gpus:g} GPUs but the "
                f"Ray cluster has {gpus:g}: add a GPU node, or ask for less (--set "
                "learner_device=cpu, reward_device=cpu, worker_gpus=0, render_gpus=0, or a "
                "smaller role_gpus)"
            )
        largest = max((float(n.get("Resources", {}).get("CPU", 0.0))
                       for n in self._ray.nodes() if n.get("Alive")), default=0.0)
        if workers and 0 < largest < self.worker_cpus:
            raise NotEnoughCapacity(
                f"an env worker asks for {self.worker_cpus:g} CPU but the largest node of the "
                f"Ray cluster has {largest:g}: lower worker_cpus (--set worker_cpus=N)"
            )
        need = (workers + render_workers) * self.worker_cpus
        if need > total:
            renderers = f" and {render_workers} render workers" if render_workers else ""
            raise NotEnoughCapacity(
                f"{workers} env workers{renderers} x {self.worker_cpus:g} CPU need {need:g} "
                f"CPUs but the Ray cluster has {total:g}: use fewer workers (--set workers=N"
                f"{', --set render_workers=N' if render_workers else ''}) or less CPU each "
                "(--set worker_cpus=0.5)"
            )

    def shutdown(self) -> None:
        """End this placement's actors: with Ray itself if this placement started it, else
        one by one, so a session the caller keeps holds no stray actors or CPUs."""
        if not self._ray.is_initialized():
            return
        if self.owned:
            self._ray.shutdown()
            return
        for actor in self._actors:
            self._ray.kill(actor)
        self._actors.clear()
        self._pinned.clear()
