import datetime

from google.protobuf import timestamp_pb2 as _timestamp_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class RunPhase(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    RUN_PHASE_UNSPECIFIED: _ClassVar[RunPhase]
    RUN_PHASE_PRETRAINING: _ClassVar[RunPhase]
    RUN_PHASE_TRAINING: _ClassVar[RunPhase]
    RUN_PHASE_FINISHED: _ClassVar[RunPhase]
RUN_PHASE_UNSPECIFIED: RunPhase
RUN_PHASE_PRETRAINING: RunPhase
RUN_PHASE_TRAINING: RunPhase
RUN_PHASE_FINISHED: RunPhase

class GetRunStatusRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class GetRunStatusResponse(_message.Message):
    __slots__ = ("task", "feedback", "phase", "env_steps", "total_steps", "labels", "label_budget", "true_return", "predicted_reward_mean", "reward_pearson", "reward_model_version", "policy_version", "heldout_accuracy", "steps_per_second", "labels_per_second", "queries_pending", "start_time", "update_time", "initial_labels", "labels_answered", "next_label_target")
    TASK_FIELD_NUMBER: _ClassVar[int]
    FEEDBACK_FIELD_NUMBER: _ClassVar[int]
    PHASE_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    TOTAL_STEPS_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    LABEL_BUDGET_FIELD_NUMBER: _ClassVar[int]
    TRUE_RETURN_FIELD_NUMBER: _ClassVar[int]
    PREDICTED_REWARD_MEAN_FIELD_NUMBER: _ClassVar[int]
    REWARD_PEARSON_FIELD_NUMBER: _ClassVar[int]
    REWARD_MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_ACCURACY_FIELD_NUMBER: _ClassVar[int]
    STEPS_PER_SECOND_FIELD_NUMBER: _ClassVar[int]
    LABELS_PER_SECOND_FIELD_NUMBER: _ClassVar[int]
    QUERIES_PENDING_FIELD_NUMBER: _ClassVar[int]
    START_TIME_FIELD_NUMBER: _ClassVar[int]
    UPDATE_TIME_FIELD_NUMBER: _ClassVar[int]
    INITIAL_LABELS_FIELD_NUMBER: _ClassVar[int]
    LABELS_ANSWERED_FIELD_NUMBER: _ClassVar[int]
    NEXT_LABEL_TARGET_FIELD_NUMBER: _ClassVar[int]
    task: str
    feedback: str
    phase: RunPhase
    env_steps: int
    total_steps: int
    labels: int
    label_budget: int
    true_return: float
    predicted_reward_mean: float
    reward_pearson: float
    reward_model_version: int
    policy_version: int
    heldout_accuracy: float
    steps_per_second: float
    labels_per_second: float
    queries_pending: int
    start_time: _timestamp_pb2.Timestamp
    update_time: _timestamp_pb2.Timestamp
    initial_labels: int
    labels_answered: int
    next_label_target: int
    def __init__(self, task: _Optional[str] = ..., feedback: _Optional[str] = ..., phase: _Optional[_Union[RunPhase, str]] = ..., env_steps: _Optional[int] = ..., total_steps: _Optional[int] = ..., labels: _Optional[int] = ..., label_budget: _Optional[int] = ..., true_return: _Optional[float] = ..., predicted_reward_mean: _Optional[float] = ..., reward_pearson: _Optional[float] = ..., reward_model_version: _Optional[int] = ..., policy_version: _Optional[int] = ..., heldout_accuracy: _Optional[float] = ..., steps_per_second: _Optional[float] = ..., labels_per_second: _Optional[float] = ..., queries_pending: _Optional[int] = ..., start_time: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., update_time: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., initial_labels: _Optional[int] = ..., labels_answered: _Optional[int] = ..., next_label_target: _Optional[int] = ...) -> None: ...

class GetRunHistoryRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class RunHistoryPoint(_message.Message):
    __slots__ = ("update_time", "env_steps", "labels", "labels_answered", "heldout_accuracy", "predicted_reward_mean", "true_return", "reward_pearson", "policy_version")
    UPDATE_TIME_FIELD_NUMBER: _ClassVar[int]
    ENV_STEPS_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    LABELS_ANSWERED_FIELD_NUMBER: _ClassVar[int]
    HELDOUT_ACCURACY_FIELD_NUMBER: _ClassVar[int]
    PREDICTED_REWARD_MEAN_FIELD_NUMBER: _ClassVar[int]
    TRUE_RETURN_FIELD_NUMBER: _ClassVar[int]
    REWARD_PEARSON_FIELD_NUMBER: _ClassVar[int]
    POLICY_VERSION_FIELD_NUMBER: _ClassVar[int]
    update_time: _timestamp_pb2.Timestamp
    env_steps: int
    labels: int
    labels_answered: int
    heldout_accuracy: float
    predicted_reward_mean: float
    true_return: float
    reward_pearson: float
    policy_version: int
    def __init__(self, update_time: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., env_steps: _Optional[int] = ..., labels: _Optional[int] = ..., labels_answered: _Optional[int] = ..., heldout_accuracy: _Optional[float] = ..., predicted_reward_mean: _Optional[float] = ..., true_return: _Optional[float] = ..., reward_pearson: _Optional[float] = ..., policy_version: _Optional[int] = ...) -> None: ...

class GetRunHistoryResponse(_message.Message):
    __slots__ = ("points", "task", "feedback")
    POINTS_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    FEEDBACK_FIELD_NUMBER: _ClassVar[int]
    points: _containers.RepeatedCompositeFieldContainer[RunHistoryPoint]
    task: str
    feedback: str
    def __init__(self, points: _Optional[_Iterable[_Union[RunHistoryPoint, _Mapping]]] = ..., task: _Optional[str] = ..., feedback: _Optional[str] = ...) -> None: ...
