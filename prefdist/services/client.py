"""A small client for a running prefdist experiment's learned reward, for RL code outside it.

::

    client = RewardModelClient("127.0.0.1:50051", token)
    client.follow(wait=60)                  # keep a local replica of r̂ up to date
    env = LearnedReward(gym.make("Pendulum-v1"), client)

:meth:`RewardModelClient.predict` asks the server for every batch;
:meth:`RewardModelClient.follow` instead streams each published weight snapshot into a local
:class:`~prefdist.reward.model.RewardModel`, so that per-step rewards cost no round trip
(:meth:`RewardModelClient.predict_local`). Errors the server answers become
:class:`RewardServiceError` carrying its status code and message.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, SupportsFloat

import grpc
import gymnasium as gym
import numpy as np

from prefdist.core.devices import resolve_device
from prefdist.reward.model import RewardModel, RewardNetSpec
from prefdist.services.auth import metadata
from prefdist.services.convert import numpy_to_tensor, space_from_proto, tensor_to_numpy
from prefdist.services.reward_model import (
    MAX_ROWS,
    SPEC_KEY,
    build_replica,
    deserialise_weights,
)
from prefdist.v1 import reward_model_pb2 as pb
from prefdist.v1 import reward_model_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)

MAX_MESSAGE_BYTES = 16 * 1024 * 1024
# Room for the message's framing and the actions next to the observations' bytes.
_REQUEST_BUDGET = MAX_MESSAGE_BYTES - 256 * 1024
ENV_REWARD_KEY = "env_reward"
VERSION_KEY = "reward_model_version"

# Codes a retry cannot cure: following stops and the error is raised to the caller.
_FATAL = frozenset({grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED,
                    grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.UNIMPLEMENTED})


class RewardServiceError(RuntimeError):
    """An RPC failed; ``code`` and ``details`` are the server's (or the channel's)."""

    def __init__(self, method: str, code: grpc.StatusCode, details: str) -> None:
        super().__init__(f"{method} failed with {code.name}: {details}")
        self.method = method
        self.code = code
        self.details = details

    @classmethod
    def from_rpc(cls, method: str, error: grpc.RpcError) -> RewardServiceError:
        code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
        details = error.details() if hasattr(error, "details") else str(error)
        return cls(method, code, details or "(no details)")


def open_channel(target: str, tls_ca: str | None = None) -> grpc.Channel:
    """A channel to ``target`` (``host:port``): plaintext, or TLS verified against the CA
    certificate in the PEM file ``tls_ca``. Message limits match the server's 16 MiB."""
    options = [("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
               ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES)]
    if tls_ca is None:
        return grpc.insecure_channel(target, options=options)
    try:
        ca = Path(tls_ca).read_bytes()
    except OSError as e:
        raise ValueError(f"cannot read the TLS CA certificate {tls_ca}: {e}") from None
    return grpc.secure_channel(target, grpc.ssl_channel_credentials(root_certificates=ca),
                               options=options)


@dataclass(frozen=True)
class RemoteModelInfo:
    """GetModelInfo's answer, with the spaces as Gymnasium spaces."""

    version: int
    ensemble_size: int
    observation_space: gym.Space
    action_space: gym.Space
    architecture: str
    target_std: float
    normalisation: tuple[tuple[float, float], ...]  # (mean, std) per member
    labels: int
    heldout_accuracy: float

    @classmethod
    def from_proto(cls, m: pb.GetModelInfoResponse) -> RemoteModelInfo:
        return cls(m.version, m.ensemble_size, space_from_proto(m.observation_space),
                   space_from_proto(m.action_space), m.architecture, m.target_std,
                   tuple((n.mean, n.std) for n in m.normalisation), m.labels,
                   m.heldout_accuracy)


def _wire_array(x: Any) -> np.ndarray:
    arr = np.asarray(x)
    # The server computes in float32 whatever it is sent; halve the bytes on the wire.
    return arr.astype(np.float32) if arr.dtype == np.float64 else arr


class RewardModelClient:
    """r̂ of a running prefdist service, by RPC or from a local replica (:meth:`follow`).

    ``timeout`` bounds each unary call; the weight stream has none. ``backoff`` is the first
    and the largest wait between reconnection attempts of :meth:`follow`, which doubles
    after each failure and starts again after a snapshot arrives. ``device`` is where the
    local replica computes (a device setting: "cpu", "auto", "cuda", "cuda:N")."""

    def __init__(self, target: str, token: str, tls_ca: str | None = None,
                 timeout: float = 10.0, *, backoff: tuple[float, float] = (0.5, 10.0),
                 device: str = "cpu") -> None:
        if not 0 < backoff[0] <= backoff[1]:
            raise ValueError(f"backoff must be (first, largest) with 0 < first <= largest, "
                             f"got {backoff}")
        self.target = target
        self.timeout = timeout
        self.backoff = backoff
        self.device = resolve_device(device, "device")  # fails here, not on the stream
        self._channel = open_channel(target, tls_ca)
        self._stub = pb_grpc.RewardModelServiceStub(self._channel)
        self._metadata = metadata(token)
        self._changed = threading.Condition()
        self._replica: RewardModel | None = None
        self._fatal: RewardServiceError | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._stream: Any = None
        self._spec: RewardNetSpec | None = None
        self._info: RemoteModelInfo | None = None
        self.last_error: Exception | None = None  # the latest reason following reconnected

    # -- RPC ---------------------------------------------------------------------------------
    def _unary(self, method: str, request: Any) -> Any:
        try:
            return getattr(self._stub, method)(request, timeout=self.timeout,
                                               metadata=self._metadata)
        except grpc.RpcError as e:
            raise RewardServiceError.from_rpc(method, e) from None

    def info(self) -> RemoteModelInfo:
        """The published model's version, spaces and normalisation."""
        return RemoteModelInfo.from_proto(self._unary("GetModelInfo", pb.GetModelInfoRequest()))

    def predict(self, obs: Any, acts: Any) -> np.ndarray:
        """r̂ of ``(N, *obs_shape)`` observations and ``(N, *act_shape)`` actions, float32
        ``(N,)``, computed by the server (split into requests that fit its limits)."""
        return self._predict(obs, acts, members=False)[0]

    def predict_members(self, obs: Any, acts: Any) -> tuple[np.ndarray, np.ndarray]:
        """r̂ ``(N,)`` and each member's normalised reward ``(ensemble_size, N)``."""
        rewards, members, _ = self._predict(obs, acts, members=True)
        assert members is not None
        return rewards, members

    def _predict(self, obs: Any, acts: Any, members: bool
                 ) -> tuple[np.ndarray, np.ndarray | None, int]:
        """(r̂, per-member rewards or None, weights version of the last request)."""
        obs, acts = _wire_array(obs), _wire_array(acts)
        if obs.ndim == 0 or acts.ndim == 0:
            raise ValueError("obs and acts must be batches: (N, *obs_shape), (N, ...)")
        if len(obs) != len(acts):
            raise ValueError(f"batch sizes differ: {len(obs)} observations, {len(acts)} actions")
        row_bytes = max(1, obs[0:1].nbytes + acts[0:1].nbytes)
        rows = max(1, min(MAX_ROWS, _REQUEST_BUDGET // row_bytes))
        rewards: list[np.ndarray] = []
        per_member: list[np.ndarray] = []
        version = 0
        for start in range(0, max(1, len(obs)), rows):
            response = self._unary("PredictRewards", pb.PredictRewardsRequest(
                observations=numpy_to_tensor(obs[start:start + rows]),
                actions=numpy_to_tensor(acts[start:start + rows]), include_members=members))
            rewards.append(tensor_to_numpy(response.rewards, "rewards"))
            version = response.version
            if members:
                per_member.append(tensor_to_numpy(response.member_rewards, "member_rewards"))
        return (np.concatenate(rewards),
                np.concatenate(per_member, axis=1) if members else None, version)

    # -- local replica -----------------------------------------------------------------------
    @property
    def version(self) -> int:
        """The local replica's weights version; 0 until the first snapshot arrived."""
        replica = self._replica
        return 0 if replica is None else replica.version

    @property
    def replica(self) -> RewardModel | None:
        """The local replica (replaced, never modified, when a new version arrives)."""
        return self._replica

    def follow(self, wait: float | None = None) -> None:
        """Start keeping a local replica up to date in a background thread (idempotent).
        With ``wait``, block until the first snapshot is loaded (see :meth:`wait_for`)."""
        if self._stop.is_set():
            raise RuntimeError("the client is closed")
        if self._thread is None:
            self._thread = threading.Thread(target=self._follow, daemon=True,
                                            name=f"prefdist-reward-follow-{self.target}")
            self._thread.start()
        if wait is not None:
            self.wait_for(1, wait)

    def wait_for(self, version: int, timeout: float) -> int:
        """Block until the replica's version is at least ``version``; returns it.
        TimeoutError if it does not arrive in time; the server's error if following
        stopped because retrying could not help (a bad token, say)."""
        with self._changed:
            self._changed.wait_for(lambda: self.version >= version or self._fatal is not None
                                   or self._stop.is_set(), timeout)
        if self._fatal is not None:
            raise self._fatal
        if self.version < version:
            reason = f" (last error: {self.last_error})" if self.last_error else ""
            raise TimeoutError(f"reward model version {version} did not arrive from "
                               f"{self.target} within {timeout} s; have {self.version}{reason}")
        return self.version

    def predict_local(self, obs: Any, acts: Any) -> np.ndarray:
        """r̂ from the local replica, float32 ``(N,)``: no RPC."""
        return self._predict_local(obs, acts)[0]

    def _predict_local(self, obs: Any, acts: Any) -> tuple[np.ndarray, int]:
        if self._fatal is not None:
            raise self._fatal
        replica = self._replica
        if replica is None:
            raise RuntimeError("no local reward model yet: call follow() and wait for the "
                               "first snapshot (follow(wait=...) or wait_for(1, ...))")
        obs, acts = _wire_array(obs), _wire_array(acts)
        if len(obs) == 0:  # the nets cannot evaluate an empty batch
            return np.zeros((0,), dtype=np.float32), replica.version
        # One replica for both: a new version may replace the attribute meanwhile.
        return replica.predict(obs, acts), replica.version

    def _follow(self) -> None:
        delay = self.backoff[0]
        while not self._stop.is_set():
            before = self.version
            try:
                self._follow_once()
            except grpc.RpcError as e:
                if self._stop.is_set():
                    break
                error = RewardServiceError.from_rpc("WatchWeights", e)
                if error.code in _FATAL:
                    log.error("stopped following the reward model: %s", error)
                    with self._changed:
                        self._fatal = error
                        self._changed.notify_all()
                    break
                self.last_error = error
            except Exception as e:  # a bad snapshot, or the channel closing under us
                if self._stop.is_set():
                    break
                self.last_error = e
            if self._stop.is_set():
                break
            if self.version > before:
                delay = self.backoff[0]
            log.info("reward model stream from %s ended (%s); reconnecting in %.1f s",
                     self.target, self.last_error, delay)
            self._stop.wait(delay)
            delay = min(2 * delay, self.backoff[1])

    def _follow_once(self) -> None:
        if self._spec is None:
            info = self._unary_raw("GetModelInfo", pb.GetModelInfoRequest())
            self._info = RemoteModelInfo.from_proto(info)
        call = self._stub.WatchWeights(pb.WatchWeightsRequest(after_version=self.version),
                                       metadata=self._metadata)
        self._stream = call
        if self._stop.is_set():  # close() ran before the call existed to be cancelled
            call.cancel()
        parts: list[bytes] = []
        version = count = 0
        for message in call:
            if message.chunk_index == 0:
                parts, version, count = [], message.version, message.chunk_count
            if (message.version != version or message.chunk_index != len(parts)
                    or message.chunk_count != count):
                raise ValueError(f"snapshot chunks out of order: got chunk "
                                 f"{message.chunk_index}/{message.chunk_count} of version "
                                 f"{message.version} after {len(parts)} of version {version}")
            parts.append(message.data)
            if len(parts) < count:
                continue
            data = b"".join(parts)
            parts = []
            digest = hashlib.sha256(data).hexdigest()
            if digest != message.sha256:
                raise ValueError(f"snapshot of version {version} is corrupt: sha256 {digest}, "
                                 f"the server says {message.sha256}")
            self._load(deserialise_weights(data))

    def _unary_raw(self, method: str, request: Any) -> Any:
        # For the follower: RpcErrors go to its retry logic unwrapped.
        return getattr(self._stub, method)(request, timeout=self.timeout,
                                           metadata=self._metadata)

    def _spec_for(self, weights: dict[str, Any]) -> RewardNetSpec:
        info = self._info
        assert info is not None
        fields = dict(weights.get(SPEC_KEY) or {})
        # A snapshot without the spec key (another server) gets what GetModelInfo says and
        # RewardNetSpec's defaults for the rest.
        fields.setdefault("members", info.ensemble_size)
        fields.setdefault("kind", info.architecture or "auto")
        fields.setdefault("target_std", info.target_std)
        known = {"members", "kind", "dropout", "use_actions", "target_std", "normalise",
                 "norm_horizon"}
        return RewardNetSpec(info.observation_space, info.action_space,
                             **{k: v for k, v in fields.items() if k in known})

    def _load(self, weights: dict[str, Any]) -> None:
        spec = self._spec_for(weights)
        self._spec = spec
        model = build_replica(spec, weights, self.device)
        with self._changed:
            if model.version > self.version:
                self._replica = model
                self._changed.notify_all()

    def close(self) -> None:
        """Stop following and close the channel (idempotent)."""
        self._stop.set()
        call = self._stream
        if call is not None:
            call.cancel()
        with self._changed:
            self._changed.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._channel.close()

    def __enter__(self) -> RewardModelClient:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _space_shape(space: gym.Space) -> tuple[int, ...]:
    return () if isinstance(space, gym.spaces.Discrete) else tuple(space.shape)


def _check_space(env_space: gym.Space, model_space: gym.Space, what: str) -> None:
    same_kind = type(env_space) is type(model_space) or (
        isinstance(env_space, gym.spaces.Box) and isinstance(model_space, gym.spaces.Box))
    if not same_kind or _space_shape(env_space) != _space_shape(model_space) or (
            isinstance(env_space, gym.spaces.Discrete) and env_space.n != model_space.n):
        raise ValueError(f"the env's {what} space {env_space} does not match the reward "
                         f"model's {model_space}")


class LearnedReward(gym.Wrapper):
    """Replaces the env's reward with r̂(o_t, a_t) from a running prefdist service.

    o_t is the observation the action was chosen from (the one ``reset`` or the previous
    ``step`` returned), not the one the step leads to; Box actions are clipped to the
    action space first, because prefdist records and fits r̂ on the actions as executed.
    The env's own reward goes to ``info["env_reward"]`` and the version of the weights
    that scored the step to ``info["reward_model_version"]``.

    With ``local`` (the default) r̂ comes from the client's replica (:meth:`~RewardModelClient
    .follow` is started, waiting up to ``wait`` seconds for the first snapshot); otherwise
    each step is one PredictRewards call. The client stays the caller's: ``close()`` on the
    env does not close it, so one client can serve many envs.
    """

    def __init__(self, env: gym.Env, client: RewardModelClient, *, local: bool = True,
                 wait: float = 30.0) -> None:
        super().__init__(env)
        self.client = client
        self.local = local
        if local:
            client.follow(wait=wait)
            replica = client.replica
            assert replica is not None
            obs_space, act_space = replica.spec.obs_space, replica.spec.act_space
        else:
            info = client.info()
            obs_space, act_space = info.observation_space, info.action_space
        _check_space(env.observation_space, obs_space, "observation")
        _check_space(env.action_space, act_space, "action")
        self._obs: Any = None

    def _scored_action(self, action: Any) -> np.ndarray:
        space = self.env.action_space
        if isinstance(space, gym.spaces.Box):
            act = np.asarray(action, dtype=np.float32).reshape(space.shape)
            return np.clip(act, space.low, space.high)
        return np.asarray(action, dtype=np.int64)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise RuntimeError("call reset() before step(): r̂ needs the observation the "
                               "first action is taken in")
        obs_t = self._obs
        obs, env_reward, terminated, truncated, info = self.env.step(action)
        batch_obs = np.asarray(obs_t)[None]
        batch_act = self._scored_action(action)[None]
        if self.local:
            rewards, version = self.client._predict_local(batch_obs, batch_act)
        else:
            rewards, _, version = self.client._predict(batch_obs, batch_act, members=False)
        self._obs = obs
        info = {**info, ENV_REWARD_KEY: float(env_reward), VERSION_KEY: version}
        return obs, float(rewards[0]), terminated, truncated, info

