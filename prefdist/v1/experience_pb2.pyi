from prefdist.v1 import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class GetExperienceSpecRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class RenderStateKey(_message.Message):
    __slots__ = ("key", "shape", "dtype")
    KEY_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    key: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    dtype: _common_pb2.DType
    def __init__(self, key: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., dtype: _Optional[_Union[_common_pb2.DType, str]] = ...) -> None: ...

class GetExperienceSpecResponse(_message.Message):
    __slots__ = ("task", "env_id", "observation_space", "action_space", "segment_length", "render_state", "true_rewards_required", "max_chunk_segments", "max_chunks_in_flight", "oracle_reward")
    TASK_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_SPACE_FIELD_NUMBER: _ClassVar[int]
    ACTION_SPACE_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_LENGTH_FIELD_NUMBER: _ClassVar[int]
    RENDER_STATE_FIELD_NUMBER: _ClassVar[int]
    TRUE_REWARDS_REQUIRED_FIELD_NUMBER: _ClassVar[int]
    MAX_CHUNK_SEGMENTS_FIELD_NUMBER: _ClassVar[int]
    MAX_CHUNKS_IN_FLIGHT_FIELD_NUMBER: _ClassVar[int]
    ORACLE_REWARD_FIELD_NUMBER: _ClassVar[int]
    task: str
    env_id: str
    observation_space: _common_pb2.Space
    action_space: _common_pb2.Space
    segment_length: int
    render_state: _containers.RepeatedCompositeFieldContainer[RenderStateKey]
    true_rewards_required: bool
    max_chunk_segments: int
    max_chunks_in_flight: int
    oracle_reward: str
    def __init__(self, task: _Optional[str] = ..., env_id: _Optional[str] = ..., observation_space: _Optional[_Union[_common_pb2.Space, _Mapping]] = ..., action_space: _Optional[_Union[_common_pb2.Space, _Mapping]] = ..., segment_length: _Optional[int] = ..., render_state: _Optional[_Iterable[_Union[RenderStateKey, _Mapping]]] = ..., true_rewards_required: _Optional[bool] = ..., max_chunk_segments: _Optional[int] = ..., max_chunks_in_flight: _Optional[int] = ..., oracle_reward: _Optional[str] = ...) -> None: ...

class ExperienceSegment(_message.Message):
    __slots__ = ("episode_id", "start_step", "observations", "actions", "render_state", "true_rewards", "policy_version")
    class RenderStateEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: _common_pb2.Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ...) -> None: ...
    EPISODE_ID_FIELD_NUMBER: _ClassVar[int]
    START_STEP_FIELD_NUMBER: _ClassVar[int]
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    RENDER_STATE_FIELD_NUMBER: _ClassVar[int]
    TRUE_REWARDS_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    episode_id: str
    start_step: int
    observations: _common_pb2.Tensor
    actions: _common_pb2.Tensor
    render_state: _containers.MessageMap[str, _common_pb2.Tensor]
    true_rewards: _common_pb2.Tensor
    policy_version: int
    def __init__(self, episode_id: _Optional[str] = ..., start_step: _Optional[int] = ..., observations: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., actions: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., render_state: _Optional[_Mapping[str, _common_pb2.Tensor]] = ..., true_rewards: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., policy_version: _Optional[int] = ...) -> None: ...

class ExperienceChunk(_message.Message):
    __slots__ = ("chunk_id", "task", "segments", "env_steps")
    CHUNK_ID_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    SEGMENTS_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    chunk_id: str
    task: str
    segments: _containers.RepeatedCompositeFieldContainer[ExperienceSegment]
    env_steps: int
    def __init__(self, chunk_id: _Optional[str] = ..., task: _Optional[str] = ..., segments: _Optional[_Iterable[_Union[ExperienceSegment, _Mapping]]] = ..., env_steps: _Optional[int] = ...) -> None: ...

class StreamExperienceRequest(_message.Message):
    __slots__ = ("chunk",)
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    chunk: ExperienceChunk
    def __init__(self, chunk: _Optional[_Union[ExperienceChunk, _Mapping]] = ...) -> None: ...

class StreamExperienceResponse(_message.Message):
    __slots__ = ("chunk_id", "duplicate", "segments_stored", "run_env_steps", "reward_model_version", "finished")
    CHUNK_ID_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    SEGMENTS_STORED_FIELD_NUMBER: _ClassVar[int]
    RUN_ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    REWARD_MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    FINISHED_FIELD_NUMBER: _ClassVar[int]
    chunk_id: str
    duplicate: bool
    segments_stored: int
    run_env_steps: int
    reward_model_version: int
    finished: bool
    def __init__(self, chunk_id: _Optional[str] = ..., duplicate: _Optional[bool] = ..., segments_stored: _Optional[int] = ..., run_env_steps: _Optional[int] = ..., reward_model_version: _Optional[int] = ..., finished: _Optional[bool] = ...) -> None: ...
