from prefdist.v1 import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class GetModelInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class MemberNormalisation(_message.Message):
    __slots__ = ("mean", "std")
    MEAN_FIELD_NUMBER: _ClassVar[int]
    STD_FIELD_NUMBER: _ClassVar[int]
    mean: float
    std: float
    def __init__(self, mean: _Optional[float] = ..., std: _Optional[float] = ...) -> None: ...

class GetModelInfoResponse(_message.Message):
    __slots__ = ("version", "ensemble_size", "observation_space", "action_space", "architecture", "target_std", "normalisation", "labels", "heldout_accuracy")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    ENSEMBLE_SIZE_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_SPACE_FIELD_NUMBER: _ClassVar[int]
    ACTION_SPACE_FIELD_NUMBER: _ClassVar[int]
    ARCHITECTURE_FIELD_NUMBER: _ClassVar[int]
    TARGET_STD_FIELD_NUMBER: _ClassVar[int]
    NORMALISATION_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_ACCURACY_FIELD_NUMBER: _ClassVar[int]
    version: int
    ensemble_size: int
    observation_space: _common_pb2.Space
    action_space: _common_pb2.Space
    architecture: str
    target_std: float
    normalisation: _containers.RepeatedCompositeFieldContainer[MemberNormalisation]
    labels: int
    heldout_accuracy: float
    def __init__(self, version: _Optional[int] = ..., ensemble_size: _Optional[int] = ..., observation_space: _Optional[_Union[_common_pb2.Space, _Mapping]] = ..., action_space: _Optional[_Union[_common_pb2.Space, _Mapping]] = ..., architecture: _Optional[str] = ..., target_std: _Optional[float] = ..., normalisation: _Optional[_Iterable[_Union[MemberNormalisation, _Mapping]]] = ..., labels: _Optional[int] = ..., heldout_accuracy: _Optional[float] = ...) -> None: ...

class PredictRewardsRequest(_message.Message):
    __slots__ = ("observations", "actions", "include_members")
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    INCLUDE_MEMBERS_FIELD_NUMBER: _ClassVar[int]
    observations: _common_pb2.Tensor
    actions: _common_pb2.Tensor
    include_members: bool
    def __init__(self, observations: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., actions: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., include_members: _Optional[bool] = ...) -> None: ...

class PredictRewardsResponse(_message.Message):
    __slots__ = ("rewards", "version", "member_rewards")
    REWARDS_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    MEMBER_REWARDS_FIELD_NUMBER: _ClassVar[int]
    rewards: _common_pb2.Tensor
    version: int
    member_rewards: _common_pb2.Tensor
    def __init__(self, rewards: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., version: _Optional[int] = ..., member_rewards: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ...) -> None: ...

class WatchWeightsRequest(_message.Message):
    __slots__ = ("after_version",)
    AFTER_VERSION_FIELD_NUMBER: _ClassVar[int]
    after_version: int
    def __init__(self, after_version: _Optional[int] = ...) -> None: ...

class WatchWeightsResponse(_message.Message):
    __slots__ = ("version", "chunk_index", "chunk_count", "data", "sha256")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    CHUNK_INDEX_FIELD_NUMBER: _ClassVar[int]
    CHUNK_COUNT_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    version: int
    chunk_index: int
    chunk_count: int
    data: bytes
    sha256: str
    def __init__(self, version: _Optional[int] = ..., chunk_index: _Optional[int] = ..., chunk_count: _Optional[int] = ..., data: _Optional[bytes] = ..., sha256: _Optional[str] = ...) -> None: ...
