"""RewardModelService: the learned reward r̂ of a running experiment, for RL code outside it.

The reward-model role calls :meth:`PublishedModel.publish` after each fit round (from its own
thread); the servicer answers from whatever was published last. Each published version gets a
replica of its own that is never modified afterwards, so predictions read it without a lock
and without touching the fitter's model, and a prediction in flight when a new version lands
finishes on the version it started with (and says so in its response).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import io
import logging
import math
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import grpc
import gymnasium as gym
import numpy as np
import torch

from prefdist.core.devices import resolve_device
from prefdist.reward.model import RewardModel, RewardNetSpec
from prefdist.reward.nets import MlpRewardEnsemble
from prefdist.services.auth import TokenTable, requires
from prefdist.services.checks import INT64_MAX
from prefdist.services.convert import (
    INTEGER_DTYPES,
    dtype_name,
    numpy_to_tensor,
    space_to_proto,
    tensor_to_numpy,
)
from prefdist.services.handlers import add_servicer
from prefdist.v1 import common_pb2
from prefdist.v1 import reward_model_pb2 as pb
from prefdist.v1 import reward_model_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)

MAX_ROWS = 65_536
CHUNK_BYTES = 1024 * 1024
_WATCH_TICK_S = 1.0  # re-check for closing this often even when nothing is published

# The snapshot's extra key: the RewardNetSpec fields other than the spaces (which
# GetModelInfo carries). Without them a client could not rebuild nets whose parameter layout
# depends on them (the CNN's dropout layers shift its state_dict keys; use_actions changes
# the MLP's input width; normalise changes what r̂ is).
SPEC_KEY = "spec"


def _loadable(value: Any, where: str) -> Any:
    """``value`` with numpy arrays and scalars replaced by tensors and Python numbers, which
    is what ``torch.load(weights_only=True)`` accepts (it refuses numpy's pickles)."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().clone()
    if isinstance(value, np.ndarray):
        if value.dtype == object:
            raise ValueError(f"weights entry {where} is an object array, which cannot be "
                             "loaded with weights_only=True")
        return torch.from_numpy(np.array(value, copy=True, order="C"))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bool | int | float | str) or value is None:
        return value
    if isinstance(value, Mapping):
        return {str(k): _loadable(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_loadable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    raise ValueError(f"weights entry {where} is a {type(value).__name__}, which cannot be "
                     "loaded with weights_only=True")


def architecture(model: RewardModel) -> str:
    """``"mlp"`` or ``"cnn"``: the spec's kind with ``"auto"`` resolved."""
    return "mlp" if isinstance(model.nets, MlpRewardEnsemble) else "cnn"


def spec_fields(spec: RewardNetSpec, arch: str) -> dict[str, Any]:
    """The spec without its spaces, as plain values that survive ``weights_only`` loading."""
    fields = {k: getattr(spec, k) for k in (
        "members", "dropout", "use_actions", "target_std", "normalise", "norm_horizon")}
    fields["kind"] = arch
    return fields


def serialise_weights(weights: Mapping[str, Any]) -> bytes:
    """``torch.save`` of a ``get_weights()`` dict, loadable with
    ``torch.load(io.BytesIO(data), weights_only=True)``."""
    buffer = io.BytesIO()
    torch.save(_loadable(weights, "weights"), buffer)
    return buffer.getvalue()


def deserialise_weights(data: bytes) -> dict[str, Any]:
    """The inverse of :func:`serialise_weights`; never runs code from the bytes."""
    loaded = torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
    if not isinstance(loaded, dict) or not {"version", "nets", "norm_mean", "norm_var",
                                            "norm_count"} <= set(loaded):
        raise ValueError("the snapshot is not a reward-model weights dict (needs version, "
                         "nets, norm_mean, norm_var, norm_count)")
    return loaded


def build_replica(spec: RewardNetSpec, weights: Mapping[str, Any],
                  device: str | torch.device = "cpu") -> RewardModel:
    """A new RewardModel holding ``weights``, computing on ``device`` (a device setting;
    the service's replicas answer PredictRewards on the CPU).

    The nets are built on the meta device and then given storage: random initialisation
    would draw from torch's global generator, and a replica built on a service or client
    thread must not shift the random stream a seeded run (or the user's RL code) relies on.
    Every parameter and buffer is then overwritten by the strict ``load_state_dict``.
    """
    with torch.device("meta"):
        model = RewardModel(spec)
    model.device = resolve_device(device, "device")
    model.nets.to_empty(device=model.device)
    try:
        model.set_weights(weights)
    except (RuntimeError, KeyError, TypeError) as e:
        raise ValueError(f"the weights do not fit the reward nets of this spec: {e}") from None
    model.nets.eval()
    return model


@dataclass(frozen=True)
class Published:
    """One published version: its replica (read-only by convention), figures and bytes."""

    version: int
    model: RewardModel
    labels: int
    heldout_accuracy: float
    architecture: str
    snapshot: bytes
    sha256: str

    def info(self) -> pb.GetModelInfoResponse:
        model = self.model
        spec = model.spec
        if spec.normalise:
            norms = [pb.MemberNormalisation(mean=float(m), std=math.sqrt(float(v) + 1e-8))
                     for m, v in zip(model.norm_mean, model.norm_var, strict=True)]
        else:
            # An un-normalised model reports the transform that is the identity, so that the
            # documented formula still gives its output.
            norms = [pb.MemberNormalisation(mean=0.0, std=spec.target_std)] * spec.members
        return pb.GetModelInfoResponse(
            version=self.version, ensemble_size=spec.members,
            observation_space=space_to_proto(spec.obs_space),
            action_space=space_to_proto(spec.act_space), architecture=self.architecture,
            target_std=spec.target_std, normalisation=norms, labels=self.labels,
            heldout_accuracy=self.heldout_accuracy)

    def chunks(self, chunk_bytes: int = CHUNK_BYTES) -> Iterator[pb.WatchWeightsResponse]:
        data = self.snapshot
        count = max(1, math.ceil(len(data) / chunk_bytes))
        for i in range(count):
            yield pb.WatchWeightsResponse(
                version=self.version, chunk_index=i, chunk_count=count,
                data=data[i * chunk_bytes:(i + 1) * chunk_bytes],
                sha256=self.sha256 if i == count - 1 else "")


Subscriber = Callable[[Published], None]


class PublishedModel:
    """The newest published r̂, shared between the fitting thread and the service."""

    def __init__(self, spec: RewardNetSpec) -> None:
        # Fail here, not at the first publish, if the spaces cannot be described on the wire.
        space_to_proto(spec.obs_space)
        space_to_proto(spec.act_space)
        self.spec = spec
        self._lock = threading.Lock()
        self._current: Published | None = None
        self._subscribers: list[Subscriber] = []

    @property
    def version(self) -> int:
        """The published version; 0 before the first publish."""
        current = self._current
        return 0 if current is None else current.version

    def latest(self) -> Published | None:
        """The newest version, or None before the first publish."""
        return self._current

    def publish(self, weights: Mapping[str, Any], labels: int, heldout_accuracy: float) -> bool:
        """Offer ``weights`` (a ``RewardModel.get_weights()`` dict) fitted on ``labels``
        labels; returns whether it became the published version. Versions not above the
        published one are ignored, and version 0 (the unfitted model) is never published.
        The replica and the snapshot are built in the calling thread, outside the lock."""
        version = int(weights["version"])
        if version <= self.version:
            return False
        loadable = _loadable(weights, "weights")
        model = build_replica(self.spec, loadable)
        arch = architecture(model)
        loadable[SPEC_KEY] = spec_fields(self.spec, arch)
        buffer = io.BytesIO()
        torch.save(loadable, buffer)
        data = buffer.getvalue()
        published = Published(version, model, int(labels), float(heldout_accuracy), arch,
                              data, hashlib.sha256(data).hexdigest())
        with self._lock:
            # Another thread may have published a newer one while this one was built.
            if version <= self.version:
                return False
            self._current = published
            subscribers = list(self._subscribers)
        for callback in subscribers:
            try:
                callback(published)
            except Exception:
                # A broken subscriber must not take the fitting thread down with it.
                log.exception("reward-model subscriber %r failed", callback)
        return True

    def subscribe(self, callback: Subscriber) -> None:
        """Call ``callback(published)`` after each new version, on the publishing thread
        (keep it short: hand off to your own loop or thread)."""
        with self._lock:
            self._subscribers.append(callback)

    def unsubscribe(self, callback: Subscriber) -> None:
        with self._lock, contextlib.suppress(ValueError):
            self._subscribers.remove(callback)


def _space_shape(space: gym.Space) -> tuple[int, ...]:
    return () if isinstance(space, gym.spaces.Discrete) else tuple(space.shape)


def _shape_text(shape: tuple[int, ...]) -> str:
    return "(" + ", ".join(["N", *map(str, shape)]) + ")"


def check_inputs(spec: RewardNetSpec, observations: common_pb2.Tensor,
                 actions: common_pb2.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Decode and check a request's tensors against the model's spaces. ValueError (to be
    INVALID_ARGUMENT) with a message naming the expected shape; OverflowError (to be
    RESOURCE_EXHAUSTED) for too many rows."""
    for name, tensor in (("observations", observations), ("actions", actions)):
        if tensor.shape and tensor.shape[0] > MAX_ROWS:
            raise OverflowError(f"{name} has {tensor.shape[0]} rows, more than the maximum of "
                                f"{MAX_ROWS}: split the batch")
    obs = tensor_to_numpy(observations, "observations")
    acts = tensor_to_numpy(actions, "actions")
    obs_shape, act_shape = _space_shape(spec.obs_space), _space_shape(spec.act_space)
    if obs.ndim != len(obs_shape) + 1 or obs.shape[1:] != obs_shape:
        raise ValueError(f"observations must have shape {_shape_text(obs_shape)} for this "
                         f"model's observation space, got {list(obs.shape)}")
    if acts.ndim != len(act_shape) + 1 or acts.shape[1:] != act_shape:
        what = ("(N,) integers for its Discrete" if isinstance(spec.act_space,
                                                                gym.spaces.Discrete)
                else f"{_shape_text(act_shape)} for its")
        raise ValueError(f"actions must have shape {what} action space, got "
                         f"{list(acts.shape)}")
    if len(obs) != len(acts):
        raise ValueError(f"batch sizes differ: {len(obs)} observations but {len(acts)} "
                         "actions; send one action per observation")
    if isinstance(spec.act_space, gym.spaces.Discrete):
        if actions.dtype not in INTEGER_DTYPES:
            raise ValueError(f"actions of a Discrete action space must be integers "
                             f"(D_TYPE_INT64 or D_TYPE_INT32), got {dtype_name(actions.dtype)}")
        low, high = int(spec.act_space.start), int(spec.act_space.start + spec.act_space.n)
        if len(acts) and (acts.min() < low or acts.max() >= high):
            raise ValueError(f"actions must lie in [{low}, {high - 1}] for the Discrete "
                             f"action space, got values from {acts.min()} to {acts.max()}")
        acts = acts.astype(np.int64)
    elif np.issubdtype(np.dtype(spec.act_space.dtype), np.floating):
        acts = acts.astype(np.float32, copy=False)
    if isinstance(spec.obs_space, gym.spaces.Box) and np.issubdtype(
            np.dtype(spec.obs_space.dtype), np.floating):
        # The nets compute in float32 anyway (common.proto: float64 is converted).
        obs = obs.astype(np.float32, copy=False)
    return obs, acts


def _predict(model: RewardModel, obs: np.ndarray, acts: np.ndarray, members: bool
             ) -> tuple[np.ndarray, np.ndarray | None]:
    if len(obs) == 0:  # the nets cannot evaluate an empty batch
        empty = np.zeros((0,), dtype=np.float32)
        return empty, np.zeros((model.members, 0), dtype=np.float32) if members else None
    if not members:
        return model.predict(obs, acts), None
    # Exactly RewardModel.predict, keeping the per-member values it averages.
    per_member = model.member_rewards(obs, acts)
    return per_member.mean(axis=0).astype(np.float32), per_member.astype(np.float32)


class RewardModelServicer(pb_grpc.RewardModelServiceServicer):
    name = pb.DESCRIPTOR.services_by_name["RewardModelService"].full_name

    def __init__(self, published: PublishedModel, tokens: TokenTable) -> None:
        self.published = published
        self.tokens = tokens
        self._loop: asyncio.AbstractEventLoop | None = None
        self._changed: asyncio.Event | None = None
        self._closing = False

    def add_to(self, server: grpc.aio.Server) -> None:
        add_servicer(server, self, pb.DESCRIPTOR.services_by_name["RewardModelService"])
        self._loop = asyncio.get_running_loop()
        self._changed = asyncio.Event()
        self.published.subscribe(self._on_publish)

    async def close(self) -> None:
        self._closing = True
        self.published.unsubscribe(self._on_publish)
        self._wake()

    # -- change notification -----------------------------------------------------------------
    def _on_publish(self, published: Published) -> None:  # the publishing thread
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                loop.call_soon_threadsafe(self._wake)

    def _wake(self) -> None:
        event = self._changed
        self._changed = asyncio.Event()
        if event is not None:
            event.set()

    async def _wait_for_change(self, timeout: float) -> None:
        event = self._changed
        assert event is not None
        with contextlib.suppress(asyncio.TimeoutError):  # not builtin TimeoutError on 3.10
            await asyncio.wait_for(event.wait(), timeout)

    async def _current(self, context: grpc.aio.ServicerContext) -> Published:
        current = self.published.latest()
        if current is None:
            await context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                                "no reward model is published yet: the first fit round has "
                                "not finished (it waits for the initial labels); retry later")
        assert current is not None
        return current

    # -- RPCs --------------------------------------------------------------------------------
    @requires()
    async def GetModelInfo(self, request: pb.GetModelInfoRequest,
                           context: grpc.aio.ServicerContext) -> pb.GetModelInfoResponse:
        return (await self._current(context)).info()

    @requires()
    async def PredictRewards(self, request: pb.PredictRewardsRequest,
                             context: grpc.aio.ServicerContext) -> pb.PredictRewardsResponse:
        current = await self._current(context)
        try:
            obs, acts = check_inputs(current.model.spec, request.observations, request.actions)
        except OverflowError as e:
            await context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, str(e))
        except ValueError as e:
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(e))
        # Off the loop: a large batch takes a while, and other calls (and the weight streams)
        # must keep being served meanwhile.
        rewards, members = await asyncio.to_thread(_predict, current.model, obs, acts,
                                                   request.include_members)
        response = pb.PredictRewardsResponse(rewards=numpy_to_tensor(rewards),
                                             version=current.version)
        if members is not None:
            response.member_rewards.CopyFrom(numpy_to_tensor(members))
        return response

    @requires()
    async def WatchWeights(self, request: pb.WatchWeightsRequest,
                           context: grpc.aio.ServicerContext):
        sent = request.after_version
        if sent > INT64_MAX:  # versions are int64 in the checkpoint and the snapshot
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                                f"after_version must be at most {INT64_MAX} (versions are "
                                f"int64), got {sent}; send 0 to start with the current one")
        while not self._closing:
            current = self.published.latest()
            if current is not None and current.version > sent:
                # Read the module constant per snapshot, so tests can shrink it.
                for message in current.chunks(CHUNK_BYTES):
                    yield message
                sent = current.version
                # Look again before waiting: versions published while this one was being
                # sent are skipped to the newest, as the proto allows.
                continue
            await self._wait_for_change(_WATCH_TICK_S)
        await context.abort(grpc.StatusCode.UNAVAILABLE,
                            "the server is shutting down; reconnect and send after_version "
                            f"{sent} to continue")
