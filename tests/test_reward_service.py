"""RewardModelService, TrainerService and the Python client, over real gRPC on 127.0.0.1."""

from __future__ import annotations

import hashlib
import io
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import grpc
import gymnasium as gym
import numpy as np
import pytest
import torch

from prefdist.reward.model import RewardModel, RewardNetSpec
from prefdist.services import reward_model as reward_service
from prefdist.services.auth import Identity, Role, TokenTable, metadata
from prefdist.services.client import (
    LearnedReward,
    RewardModelClient,
    RewardServiceError,
    open_channel,
)
from prefdist.services.convert import (
    numpy_to_tensor,
    space_from_proto,
    space_to_proto,
    tensor_to_numpy,
)
from prefdist.services.reward_model import MAX_ROWS, PublishedModel, RewardModelServicer
from prefdist.services.server import ServerConfig, ServiceHost
from prefdist.services.trainer import RunStatusBoard, TrainerServicer
from prefdist.v1 import (
    common_pb2,
    reward_model_pb2,
    reward_model_pb2_grpc,
    trainer_pb2,
    trainer_pb2_grpc,
)

TOKEN = "reward-test-token-0123456789abcdef"
MD = metadata(TOKEN)
CODE = grpc.StatusCode


def pendulum_spec() -> RewardNetSpec:
    env = gym.make("Pendulum-v1")
    return RewardNetSpec(env.observation_space, env.action_space)


SPEC = pendulum_spec()


def make_model(version: int) -> RewardModel:
    """A model whose weights and normalisation differ per version."""
    model = RewardModel(SPEC, seed=version)
    rng = np.random.default_rng(version)
    model.update_normalisation(rng.normal(size=(256, 3)).astype(np.float32),
                               rng.uniform(-2, 2, size=(256, 1)).astype(np.float32))
    model.version = version
    return model


def batch(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 3)).astype(np.float32),
            rng.uniform(-2, 2, size=(n, 1)).astype(np.float32))


def tokens() -> TokenTable:
    return TokenTable({TOKEN: Identity("alice", Role.LABELER)})


def start_host(published: PublishedModel, board: RunStatusBoard, port: int = 0) -> ServiceHost:
    table = tokens()  # one server, one table (its call budgets count each token across both)
    return ServiceHost([RewardModelServicer(published, table), TrainerServicer(board, table)],
                       ServerConfig(listen=f"127.0.0.1:{port}", reflection=False,
                                    grace_seconds=0.5))


@dataclass
class Service:
    host: ServiceHost
    published: PublishedModel
    board: RunStatusBoard
    stub: reward_model_pb2_grpc.RewardModelServiceStub
    trainer: trainer_pb2_grpc.TrainerServiceStub

    def publish(self, model: RewardModel, labels: int = 10, accuracy: float = 0.75) -> bool:
        return self.published.publish(model.get_weights(), labels, accuracy)


@pytest.fixture
def service() -> Iterator[Service]:
    published, board = PublishedModel(SPEC), RunStatusBoard()
    host = start_host(published, board)
    channel = open_channel(host.address)
    try:
        yield Service(host, published, board, reward_model_pb2_grpc.RewardModelServiceStub(channel),
                      trainer_pb2_grpc.TrainerServiceStub(channel))
    finally:
        channel.close()
        host.stop(grace=0.2)


@pytest.fixture
def client(service: Service) -> Iterator[RewardModelClient]:
    c = RewardModelClient(service.host.address, TOKEN, backoff=(0.05, 0.2))
    try:
        yield c
    finally:
        c.close()


def rpc_error(fn: Callable[[], object]) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as info:
        fn()
    return info.value


def predict_request(obs: np.ndarray, acts: np.ndarray, members: bool = False
                    ) -> reward_model_pb2.PredictRewardsRequest:
    return reward_model_pb2.PredictRewardsRequest(
        observations=numpy_to_tensor(obs), actions=numpy_to_tensor(acts),
        include_members=members)


def assert_serving(service: Service) -> None:
    """The server answers a valid call correctly after whatever came before."""
    obs, acts = batch(4, seed=99)
    current = service.published.latest()
    if current is None:
        status = service.trainer.GetRunStatus(trainer_pb2.GetRunStatusRequest(), metadata=MD,
                                              timeout=5)
        assert status.start_time.seconds > 0
        return
    response = service.stub.PredictRewards(predict_request(obs, acts), metadata=MD, timeout=5)
    np.testing.assert_allclose(tensor_to_numpy(response.rewards),
                               current.model.predict(obs, acts), rtol=1e-6)


def read_snapshot(call: Iterator[reward_model_pb2.WatchWeightsResponse]
                  ) -> tuple[int, bytes, list[reward_model_pb2.WatchWeightsResponse]]:
    first = next(call)
    chunks = [first]
    while len(chunks) < first.chunk_count:
        chunks.append(next(call))
    assert [c.chunk_index for c in chunks] == list(range(first.chunk_count))
    assert {c.version for c in chunks} == {first.version}
    data = b"".join(c.data for c in chunks)
    assert all(c.sha256 == "" for c in chunks[:-1])
    assert chunks[-1].sha256 == hashlib.sha256(data).hexdigest()
    return first.version, data, chunks


# -- conversion --------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.uint8, np.int32, np.int64])
def test_tensor_round_trip(dtype: type) -> None:
    arr = (np.arange(24).reshape(2, 3, 4) % 7).astype(dtype)
    back = tensor_to_numpy(numpy_to_tensor(arr))
    assert back.dtype == arr.dtype and back.shape == arr.shape
    np.testing.assert_array_equal(back, arr)
    back[0, 0, 0] = 1  # writable, not a view of the message


def test_tensor_to_numpy_refuses_inconsistent_tensors() -> None:
    with pytest.raises(ValueError, match="D_TYPE_UNSPECIFIED"):
        tensor_to_numpy(common_pb2.Tensor(shape=[1], data=b"\0" * 4), "observations")
    with pytest.raises(ValueError, match=r"observations has 7 bytes.*needs 2 x 4 = 8"):
        tensor_to_numpy(common_pb2.Tensor(shape=[2], dtype=common_pb2.D_TYPE_FLOAT32,
                                          data=b"\0" * 7), "observations")
    with pytest.raises(ValueError, match="negative dimension"):
        tensor_to_numpy(common_pb2.Tensor(shape=[-1], dtype=common_pb2.D_TYPE_FLOAT32))
    with pytest.raises(ValueError, match="cannot be sent"):
        numpy_to_tensor(np.zeros(2, dtype=np.complex64))


@pytest.mark.parametrize("space", [
    SPEC.obs_space, SPEC.act_space, gym.spaces.Discrete(6), gym.spaces.Discrete(3, start=-1),
    gym.spaces.Box(0, 255, (84, 84, 4), np.uint8),
    gym.spaces.Box(-np.inf, np.inf, (2, 2), np.float64),
])
def test_space_round_trip(space: gym.Space) -> None:
    assert space_from_proto(space_to_proto(space)) == space


# -- PublishedModel ----------------------------------------------------------------------------
def test_publish_takes_only_newer_versions_and_notifies() -> None:
    published = PublishedModel(SPEC)
    seen: list[int] = []
    published.subscribe(lambda p: seen.append(p.version))
    assert published.latest() is None
    assert not published.publish(make_model(0).get_weights(), 0, math.nan)  # unfitted
    assert published.publish(make_model(2).get_weights(), 10, 0.6)
    assert not published.publish(make_model(2).get_weights(), 10, 0.6)
    assert not published.publish(make_model(1).get_weights(), 10, 0.6)
    assert published.publish(make_model(3).get_weights(), 20, 0.7)
    assert seen == [2, 3] and published.version == 3
    latest = published.latest()
    assert latest is not None and latest.labels == 20 and latest.heldout_accuracy == 0.7


def test_replica_is_independent_of_the_fitters_model_and_rng() -> None:
    published = PublishedModel(SPEC)
    model = make_model(1)
    obs, acts = batch(16)
    expected = model.predict(obs, acts)
    rng_before = torch.get_rng_state()
    published.publish(model.get_weights(), 5, 0.5)
    assert torch.equal(rng_before, torch.get_rng_state())  # building it drew no random numbers
    with torch.no_grad():  # the fitter goes on training its own model
        for p in model.nets.parameters():
            p.add_(1.0)
    latest = published.latest()
    assert latest is not None and latest.model is not model
    np.testing.assert_array_equal(latest.model.predict(obs, acts), expected)


def test_snapshot_loads_weights_only_into_set_weights() -> None:
    published = PublishedModel(SPEC)
    model = make_model(4)
    published.publish(model.get_weights(), 5, 0.5)
    latest = published.latest()
    assert latest is not None
    loaded = torch.load(io.BytesIO(latest.snapshot), weights_only=True)
    assert loaded["version"] == 4
    fresh = RewardModel(SPEC)
    assert fresh.set_weights(loaded)
    obs, acts = batch(32)
    np.testing.assert_array_equal(fresh.predict(obs, acts), model.predict(obs, acts))


# -- GetModelInfo ------------------------------------------------------------------------------
def test_before_first_publish_every_rpc_is_failed_precondition(service: Service) -> None:
    obs, acts = batch(2)
    for fn in (lambda: service.stub.GetModelInfo(reward_model_pb2.GetModelInfoRequest(),
                                                 metadata=MD, timeout=5),
               lambda: service.stub.PredictRewards(predict_request(obs, acts), metadata=MD,
                                                   timeout=5)):
        error = rpc_error(fn)
        assert error.code() == CODE.FAILED_PRECONDITION
        assert "no reward model is published yet" in error.details()
        assert_serving(service)


def test_unauthenticated_without_a_valid_token(service: Service) -> None:
    service.publish(make_model(1))
    obs, acts = batch(2)
    calls = [
        lambda md: service.stub.GetModelInfo(reward_model_pb2.GetModelInfoRequest(),
                                             metadata=md, timeout=5),
        lambda md: service.stub.PredictRewards(predict_request(obs, acts), metadata=md,
                                               timeout=5),
        lambda md: next(service.stub.WatchWeights(reward_model_pb2.WatchWeightsRequest(),
                                                  metadata=md, timeout=5)),
        lambda md: service.trainer.GetRunStatus(trainer_pb2.GetRunStatusRequest(),
                                                metadata=md, timeout=5),
    ]
    for call in calls:
        for md, detail in [((), "no bearer token"), (metadata("x" * 32), "unknown token")]:
            error = rpc_error(lambda: call(md))  # noqa: B023 (called at once)
            assert error.code() == CODE.UNAUTHENTICATED
            assert detail in error.details()
            assert_serving(service)


def test_model_info_describes_the_published_model(service: Service) -> None:
    model = make_model(3)
    service.publish(model, labels=42, accuracy=0.81)
    info = service.stub.GetModelInfo(reward_model_pb2.GetModelInfoRequest(), metadata=MD,
                                     timeout=5)
    assert info.version == 3 and info.ensemble_size == SPEC.members
    assert space_from_proto(info.observation_space) == SPEC.obs_space
    assert space_from_proto(info.action_space) == SPEC.act_space
    assert info.architecture == "mlp" and info.target_std == SPEC.target_std
    assert info.labels == 42 and info.heldout_accuracy == pytest.approx(0.81)
    np.testing.assert_allclose([n.mean for n in info.normalisation], model.norm_mean)
    np.testing.assert_allclose([n.std for n in info.normalisation],
                               np.sqrt(model.norm_var + 1e-8))
    # The documented formula reproduces the members' normalised outputs.
    obs, acts = batch(8)
    raw = model.raw_rewards(obs, acts)
    formula = np.stack([info.target_std * (raw[m] - n.mean) / n.std
                        for m, n in enumerate(info.normalisation)])
    np.testing.assert_allclose(formula, model.member_rewards(obs, acts), rtol=1e-6)


# -- PredictRewards ----------------------------------------------------------------------------
def test_predictions_equal_the_models(service: Service) -> None:
    model = make_model(1)
    service.publish(model)
    obs, acts = batch(500)
    response = service.stub.PredictRewards(predict_request(obs, acts, members=True),
                                           metadata=MD, timeout=5)
    assert response.version == 1
    rewards = tensor_to_numpy(response.rewards)
    assert rewards.dtype == np.float32 and rewards.shape == (500,)
    np.testing.assert_allclose(rewards, model.predict(obs, acts), rtol=1e-6, atol=1e-6)
    members = tensor_to_numpy(response.member_rewards)
    assert members.dtype == np.float32 and members.shape == (SPEC.members, 500)
    np.testing.assert_allclose(members, model.member_rewards(obs, acts), rtol=1e-5, atol=1e-6)
    # float64 is converted by the server; an empty batch gives an empty answer.
    response = service.stub.PredictRewards(
        predict_request(obs.astype(np.float64), acts.astype(np.float64)), metadata=MD, timeout=5)
    np.testing.assert_allclose(tensor_to_numpy(response.rewards), model.predict(obs, acts),
                               rtol=1e-6, atol=1e-6)
    assert not response.HasField("member_rewards") or not response.member_rewards.shape
    empty = service.stub.PredictRewards(predict_request(obs[:0], acts[:0]), metadata=MD,
                                        timeout=5)
    assert tensor_to_numpy(empty.rewards).shape == (0,)
    # A newer version is used as soon as it is published.
    newer = make_model(2)
    service.publish(newer)
    response = service.stub.PredictRewards(predict_request(obs, acts), metadata=MD, timeout=5)
    assert response.version == 2
    np.testing.assert_allclose(tensor_to_numpy(response.rewards), newer.predict(obs, acts),
                               rtol=1e-6, atol=1e-6)


def _tensor(shape: list[int], dtype: int = common_pb2.D_TYPE_FLOAT32,
            nbytes: int | None = None) -> common_pb2.Tensor:
    size = 4 if dtype in (common_pb2.D_TYPE_FLOAT32, common_pb2.D_TYPE_INT32) else 8
    n = math.prod(shape) * size if nbytes is None else nbytes
    return common_pb2.Tensor(shape=shape, dtype=dtype, data=b"\0" * n)


@pytest.mark.parametrize(("observations", "actions", "code", "detail"), [
    (_tensor([5, 4]), _tensor([5, 1]), CODE.INVALID_ARGUMENT,
     "observations must have shape (N, 3) for this model's observation space, got [5, 4]"),
    (_tensor([3]), _tensor([3, 1]), CODE.INVALID_ARGUMENT, "observations must have shape (N, 3)"),
    (_tensor([5, 3]), _tensor([5, 2]), CODE.INVALID_ARGUMENT,
     "actions must have shape (N, 1) for its action space, got [5, 2]"),
    (_tensor([5, 3]), _tensor([4, 1]), CODE.INVALID_ARGUMENT,
     "batch sizes differ: 5 observations but 4 actions"),
    (_tensor([5, 3], common_pb2.D_TYPE_UNSPECIFIED, 60), _tensor([5, 1]), CODE.INVALID_ARGUMENT,
     "observations: dtype is D_TYPE_UNSPECIFIED"),
    (_tensor([5, 3]), _tensor([5, 1], common_pb2.D_TYPE_UNSPECIFIED, 20), CODE.INVALID_ARGUMENT,
     "actions: dtype is D_TYPE_UNSPECIFIED"),
    (_tensor([5, 3], nbytes=59), _tensor([5, 1]), CODE.INVALID_ARGUMENT,
     "observations has 59 bytes of data, but shape [5, 3] of D_TYPE_FLOAT32 needs 15 x 4 = 60"),
    (_tensor([5, 3]), _tensor([5, 1], common_pb2.D_TYPE_FLOAT64, 20), CODE.INVALID_ARGUMENT,
     "actions has 20 bytes of data, but shape [5, 1] of D_TYPE_FLOAT64 needs 5 x 8 = 40"),
    (_tensor([MAX_ROWS + 1, 3]), _tensor([MAX_ROWS + 1, 1]), CODE.RESOURCE_EXHAUSTED,
     f"observations has {MAX_ROWS + 1} rows, more than the maximum of 65536: split the batch"),
    (_tensor([5] + [1] * 40), _tensor([5, 1]), CODE.INVALID_ARGUMENT,
     "observations has 41 dimensions in its shape, more than the 32 an array may have"),
    (_tensor([0, 2**62]), _tensor([0, 1]), CODE.INVALID_ARGUMENT,
     "observations's shape [0, 4611686018427387904] describes more bytes than an array"),
    (_tensor([5, 3]), _tensor([5, 1], 2**31 - 1, 20), CODE.INVALID_ARGUMENT,
     "actions: dtype 2147483647 is not a known DType"),
], ids=["obs-shape", "obs-rank", "act-shape", "batch-sizes", "obs-dtype", "act-dtype",
        "obs-bytes", "act-bytes", "rows", "obs-dimensions", "obs-overflow", "act-dtype-range"])
def test_predict_refusals(service: Service, observations: common_pb2.Tensor,
                          actions: common_pb2.Tensor, code: grpc.StatusCode, detail: str
                          ) -> None:
    service.publish(make_model(1))
    request = reward_model_pb2.PredictRewardsRequest(observations=observations, actions=actions)
    error = rpc_error(lambda: service.stub.PredictRewards(request, metadata=MD, timeout=5))
    assert error.code() == code
    assert detail in error.details()
    assert_serving(service)


def test_exactly_the_row_limit_is_served(service: Service) -> None:
    model = make_model(1)
    service.publish(model)
    obs, acts = batch(MAX_ROWS)
    response = service.stub.PredictRewards(predict_request(obs, acts), metadata=MD, timeout=10)
    np.testing.assert_allclose(tensor_to_numpy(response.rewards), model.predict(obs, acts),
                               rtol=1e-6, atol=1e-6)


def test_predictions_run_off_the_event_loop(service: Service, monkeypatch: pytest.MonkeyPatch
                                            ) -> None:
    service.publish(make_model(1))
    entered, release = threading.Event(), threading.Event()
    original = reward_service._predict

    def slow(*args: object) -> object:
        entered.set()
        release.wait(5)
        return original(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(reward_service, "_predict", slow)
    obs, acts = batch(4)
    future = service.stub.PredictRewards.future(predict_request(obs, acts), metadata=MD,
                                                timeout=10)
    assert entered.wait(5)
    # The loop is free while the prediction is blocked in its worker thread.
    info = service.stub.GetModelInfo(reward_model_pb2.GetModelInfoRequest(), metadata=MD,
                                     timeout=2)
    assert info.version == 1
    release.set()
    assert future.result().version == 1


# -- WatchWeights ------------------------------------------------------------------------------
def test_watch_sends_current_then_each_new_version(service: Service,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(reward_service, "CHUNK_BYTES", 8 * 1024)  # force several chunks
    service.publish(make_model(1))
    call = service.stub.WatchWeights(reward_model_pb2.WatchWeightsRequest(after_version=0),
                                     metadata=MD, timeout=10)
    try:
        version, data, chunks = read_snapshot(call)
        assert version == 1 and len(chunks) > 1
        assert all(len(c.data) <= 8 * 1024 for c in chunks)
        latest = service.published.latest()
        assert latest is not None and data == latest.snapshot
        weights = torch.load(io.BytesIO(data), weights_only=True)
        replica = RewardModel(SPEC)
        replica.set_weights(weights)
        obs, acts = batch(16)
        np.testing.assert_allclose(replica.predict(obs, acts), make_model(1).predict(obs, acts))

        newer = make_model(2)
        service.publish(newer)
        version, data, _ = read_snapshot(call)
        assert version == 2
        replica.set_weights(torch.load(io.BytesIO(data), weights_only=True))
        np.testing.assert_allclose(replica.predict(obs, acts), newer.predict(obs, acts))
        assert_serving(service)
    finally:
        call.cancel()


def test_watch_default_chunks_fit_a_mebibyte(service: Service) -> None:
    service.publish(make_model(1))
    call = service.stub.WatchWeights(reward_model_pb2.WatchWeightsRequest(), metadata=MD,
                                     timeout=10)
    try:
        _, _, chunks = read_snapshot(call)
        assert all(len(c.data) <= 1024 * 1024 for c in chunks)
    finally:
        call.cancel()


def test_watch_skips_versions_not_after_after_version(service: Service) -> None:
    service.publish(make_model(1))
    call = service.stub.WatchWeights(reward_model_pb2.WatchWeightsRequest(after_version=1),
                                     metadata=MD, timeout=10)
    try:
        time.sleep(0.1)  # time for a wrong send of version 1 to arrive first
        service.publish(make_model(2))
        version, _, _ = read_snapshot(call)
        assert version == 2
    finally:
        call.cancel()


@pytest.mark.parametrize("after", [2**63, 2**64 - 1])
def test_watch_refuses_an_after_version_beyond_int64(service: Service, after: int) -> None:
    service.publish(make_model(1))
    call = service.stub.WatchWeights(reward_model_pb2.WatchWeightsRequest(after_version=after),
                                     metadata=MD, timeout=5)
    error = rpc_error(lambda: next(call))
    assert error.code() == CODE.INVALID_ARGUMENT
    assert f"after_version must be at most {2**63 - 1}" in error.details()
    # The largest int64 is a valid after_version: nothing is newer, so nothing comes.
    call = service.stub.WatchWeights(
        reward_model_pb2.WatchWeightsRequest(after_version=2**63 - 1), metadata=MD, timeout=0.5)
    assert rpc_error(lambda: next(call)).code() == CODE.DEADLINE_EXCEEDED
    assert_serving(service)


@pytest.mark.parametrize(("service_name", "method"), [
    ("RewardModelService", "GetModelInfo"), ("RewardModelService", "PredictRewards"),
    ("RewardModelService", "WatchWeights"), ("TrainerService", "GetRunStatus")])
def test_a_corrupt_request_is_invalid_argument(service: Service, service_name: str,
                                               method: str) -> None:
    service.publish(make_model(1))
    descriptor = (reward_model_pb2 if service_name == "RewardModelService" else trainer_pb2
                  ).DESCRIPTOR.services_by_name[service_name].methods_by_name[method]
    channel = open_channel(service.host.address)
    try:
        make = channel.unary_stream if descriptor.server_streaming else channel.unary_unary
        call = make(f"/{descriptor.containing_service.full_name}/{method}")
        error = rpc_error(lambda: list(call(b"\x0a\x05ab", metadata=MD, timeout=5)) if
                          descriptor.server_streaming else call(b"\x0a\x05ab", metadata=MD,
                                                                timeout=5))
    finally:
        channel.close()
    assert error.code() == CODE.INVALID_ARGUMENT, error.details()
    assert f"not a valid {descriptor.input_type.full_name} message" in error.details()
    assert_serving(service)


def test_watch_ends_unavailable_at_shutdown(service: Service) -> None:
    service.publish(make_model(1))
    call = service.stub.WatchWeights(reward_model_pb2.WatchWeightsRequest(), metadata=MD,
                                     timeout=10)
    assert read_snapshot(call)[0] == 1
    service.host.stop(grace=1.0)
    error = rpc_error(lambda: next(call))
    assert error.code() == CODE.UNAVAILABLE
    assert "shutting down" in error.details() and "after_version 1" in error.details()


# -- client ------------------------------------------------------------------------------------
def test_client_predict_splits_large_batches(service: Service, client: RewardModelClient
                                             ) -> None:
    model = make_model(1)
    service.publish(model)
    obs, acts = batch(MAX_ROWS + 4_464)
    np.testing.assert_allclose(client.predict(obs, acts), model.predict(obs, acts), rtol=1e-6,
                               atol=1e-6)
    rewards, members = client.predict_members(obs[:10].astype(np.float64), acts[:10])
    np.testing.assert_allclose(rewards, model.predict(obs[:10], acts[:10]), rtol=1e-6)
    np.testing.assert_allclose(members, model.member_rewards(obs[:10], acts[:10]), rtol=1e-5)
    info = client.info()
    assert info.version == 1 and info.observation_space == SPEC.obs_space
    assert info.action_space == SPEC.act_space and len(info.normalisation) == SPEC.members


def test_client_errors_carry_the_servers_details(service: Service, client: RewardModelClient
                                                 ) -> None:
    with pytest.raises(RewardServiceError, match="FAILED_PRECONDITION: no reward model"):
        client.info()
    service.publish(make_model(1))
    obs, acts = batch(3)
    with pytest.raises(RewardServiceError, match=r"observations must have shape \(N, 3\)") as e:
        client.predict(obs[:, :2], acts)
    assert e.value.code == CODE.INVALID_ARGUMENT and e.value.method == "PredictRewards"
    with RewardModelClient(service.host.address, "y" * 32) as stranger:
        with pytest.raises(RewardServiceError, match="UNAUTHENTICATED: unknown token"):
            stranger.predict(obs, acts)
        with pytest.raises(RewardServiceError, match="UNAUTHENTICATED"):
            stranger.follow(wait=5)
    assert_serving(service)


def test_follow_keeps_a_local_replica(service: Service, client: RewardModelClient) -> None:
    client.follow()  # before the first publish: it waits, retrying
    with pytest.raises(RuntimeError, match="no local reward model yet"):
        client.predict_local(*batch(2))
    time.sleep(0.1)
    first = make_model(1)
    service.publish(first)
    assert client.wait_for(1, timeout=5) == 1
    obs, acts = batch(64)
    np.testing.assert_allclose(client.predict_local(obs, acts), first.predict(obs, acts),
                               rtol=1e-6, atol=1e-6)
    second = make_model(2)
    service.publish(second)
    assert client.wait_for(2, timeout=5) == 2 and client.version == 2
    np.testing.assert_allclose(client.predict_local(obs, acts), second.predict(obs, acts),
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(client.predict_local(obs, acts), client.predict(obs, acts),
                               rtol=1e-6, atol=1e-6)


def test_follow_reconnects_after_the_server_restarts(service: Service,
                                                     client: RewardModelClient) -> None:
    service.publish(make_model(1))
    client.follow(wait=5)
    port = service.host.port
    service.host.stop(grace=0.2)
    published, board = PublishedModel(SPEC), RunStatusBoard()
    restarted = start_host(published, board, port=port)
    try:
        newer = make_model(2)
        published.publish(newer.get_weights(), 20, 0.8)
        assert client.wait_for(2, timeout=10) == 2
        obs, acts = batch(16)
        np.testing.assert_allclose(client.predict_local(obs, acts), newer.predict(obs, acts),
                                   rtol=1e-6, atol=1e-6)
    finally:
        restarted.stop(grace=0.2)


# -- LearnedReward -----------------------------------------------------------------------------
@pytest.mark.parametrize("local", [True, False], ids=["local", "rpc"])
def test_learned_reward_scores_the_observation_the_action_was_chosen_from(
        service: Service, client: RewardModelClient, local: bool) -> None:
    model = make_model(1)
    service.publish(model)
    env = LearnedReward(gym.make("Pendulum-v1"), client, local=local, wait=5)
    reference = gym.make("Pendulum-v1")
    obs, _ = env.reset(seed=3)
    ref_obs, _ = reference.reset(seed=3)
    np.testing.assert_array_equal(obs, ref_obs)
    rng = np.random.default_rng(0)
    differs = False
    for _ in range(25):
        # Beyond the bounds sometimes: Pendulum clips, and so does what r̂ is fitted on.
        action = rng.uniform(-3, 3, size=(1,)).astype(np.float32)
        next_obs, reward, terminated, truncated, info = env.step(action)
        ref_next, ref_reward, *_ = reference.step(action)
        executed = np.clip(action, -2, 2)[None]
        expected = model.predict(obs[None].astype(np.float32), executed)[0]
        assert reward == pytest.approx(float(expected), rel=1e-5, abs=1e-6)
        on_next = model.predict(next_obs[None].astype(np.float32), executed)[0]
        differs |= not math.isclose(float(on_next), reward, rel_tol=1e-3)
        assert info["env_reward"] == ref_reward
        assert info["reward_model_version"] == 1
        np.testing.assert_array_equal(next_obs, ref_next)
        assert not terminated and not truncated
        obs = next_obs
    assert differs  # the check above tells o_t from o_{t+1}
    env.close()


def test_learned_reward_refuses_a_mismatched_env(service: Service,
                                                 client: RewardModelClient) -> None:
    service.publish(make_model(1))
    with pytest.raises(ValueError, match="observation space"):
        LearnedReward(gym.make("CartPole-v1"), client, local=False)


# -- TrainerService ----------------------------------------------------------------------------
def test_run_status_round_trips(service: Service) -> None:
    before = service.trainer.GetRunStatus(trainer_pb2.GetRunStatusRequest(), metadata=MD,
                                          timeout=5)
    assert before.phase == trainer_pb2.RUN_PHASE_UNSPECIFIED
    assert math.isnan(before.true_return) and math.isnan(before.heldout_accuracy)
    fields = dict(task="pendulum", feedback="oracle", env_steps=np.int64(12_000),
                  total_steps=1_000_000, labels=150, label_budget=700, true_return=-812.5,
                  predicted_reward_mean=0.125, reward_pearson=0.5, reward_model_version=7,
                  policy_version=6, heldout_accuracy=0.875, steps_per_second=2500.0,
                  labels_per_second=0.25, queries_pending=4, start_time=1_700_000_000.5,
                  update_time=1_700_000_100.25, initial_labels=175, labels_answered=160,
                  next_label_target=190)
    service.board.update(phase="training", **fields)
    status = service.trainer.GetRunStatus(trainer_pb2.GetRunStatusRequest(), metadata=MD,
                                          timeout=5)
    assert status.phase == trainer_pb2.RUN_PHASE_TRAINING
    for name, value in fields.items():
        if name in ("start_time", "update_time"):
            assert getattr(status, name).ToNanoseconds() / 1e9 == pytest.approx(value)
        else:
            assert getattr(status, name) == value, name
    service.board.update(phase="finished")
    status = service.trainer.GetRunStatus(trainer_pb2.GetRunStatusRequest(), metadata=MD,
                                          timeout=5)
    assert status.phase == trainer_pb2.RUN_PHASE_FINISHED and status.env_steps == 12_000
    assert status.update_time.ToNanoseconds() / 1e9 > 1_700_000_100.25  # stamped anew


def test_run_status_board_reads_live_figures_on_every_call() -> None:
    counts = {"labels": 3, "labels_answered": 4, "queries_pending": 2}
    board = RunStatusBoard(lambda: dict(counts), labels=1, labels_answered=1, env_steps=10)
    assert board.to_proto().labels == 3  # the live figure, not the reported one
    counts["labels_answered"] = 9
    status = board.to_proto()
    assert (status.labels, status.labels_answered, status.queries_pending,
            status.env_steps) == (3, 9, 2, 10)
    board.update(labels=100, queries_pending=50)  # a later report does not hide them
    assert (board.to_proto().labels, board.snapshot()["queries_pending"]) == (3, 2)

    def broken() -> dict[str, int]:
        raise RuntimeError("the queue is gone")

    for live in (broken, lambda: {"labels": -1}, lambda: {"phase": "finished"},
                 lambda: {"no_such_field": 1}):
        fallback = RunStatusBoard(live, labels=5, labels_answered=6)
        status = fallback.to_proto()  # never fails: the reported figures stand
        assert (status.labels, status.labels_answered) == (5, 6)


def test_run_status_board_refuses_bad_fields() -> None:
    board = RunStatusBoard()
    with pytest.raises(ValueError, match=r"unknown run status field.*env_step"):
        board.update(env_step=1)
    with pytest.raises(ValueError, match="phase must be one of pretraining, training"):
        board.update(phase="RUN_PHASE_TRAINING")
    with pytest.raises(ValueError, match="labels must be a non-negative integer"):
        board.update(labels=-1)
    with pytest.raises(ValueError, match="env_steps must be a non-negative integer"):
        board.update(env_steps=3.5, labels=2)
    assert board.snapshot()["labels"] == 0  # the refused update changed nothing
