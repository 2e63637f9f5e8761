import datetime

from google.protobuf import duration_pb2 as _duration_pb2
from google.protobuf import timestamp_pb2 as _timestamp_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Role(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ROLE_UNSPECIFIED: _ClassVar[Role]
    ROLE_LABELER: _ClassVar[Role]
    ROLE_ORACLE: _ClassVar[Role]
    ROLE_ADMIN: _ClassVar[Role]
    ROLE_AGENT: _ClassVar[Role]

class Choice(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CHOICE_UNSPECIFIED: _ClassVar[Choice]
    CHOICE_LEFT: _ClassVar[Choice]
    CHOICE_RIGHT: _ClassVar[Choice]
    CHOICE_TIE: _ClassVar[Choice]
    CHOICE_INCOMPARABLE: _ClassVar[Choice]
ROLE_UNSPECIFIED: Role
ROLE_LABELER: Role
ROLE_ORACLE: Role
ROLE_ADMIN: Role
ROLE_AGENT: Role
CHOICE_UNSPECIFIED: Choice
CHOICE_LEFT: Choice
CHOICE_RIGHT: Choice
CHOICE_TIE: Choice
CHOICE_INCOMPARABLE: Choice

class Clip(_message.Message):
    __slots__ = ("clip_id", "segment_id", "media_type", "width", "height", "fps", "frames", "size_bytes", "sha256", "steps", "true_return")
    CLIP_ID_FIELD_NUMBER: _ClassVar[int]
    SEGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    MEDIA_TYPE_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    FPS_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    SIZE_BYTES_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    TRUE_RETURN_FIELD_NUMBER: _ClassVar[int]
    clip_id: str
    segment_id: str
    media_type: str
    width: int
    height: int
    fps: float
    frames: int
    size_bytes: int
    sha256: str
    steps: int
    true_return: float
    def __init__(self, clip_id: _Optional[str] = ..., segment_id: _Optional[str] = ..., media_type: _Optional[str] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., fps: _Optional[float] = ..., frames: _Optional[int] = ..., size_bytes: _Optional[int] = ..., sha256: _Optional[str] = ..., steps: _Optional[int] = ..., true_return: _Optional[float] = ...) -> None: ...

class TaskInfo(_message.Message):
    __slots__ = ("name", "env_id", "instructions")
    NAME_FIELD_NUMBER: _ClassVar[int]
    ENV_ID_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTIONS_FIELD_NUMBER: _ClassVar[int]
    name: str
    env_id: str
    instructions: str
    def __init__(self, name: _Optional[str] = ..., env_id: _Optional[str] = ..., instructions: _Optional[str] = ...) -> None: ...

class Query(_message.Message):
    __slots__ = ("query_id", "left", "right", "task", "create_time", "side_by_side")
    QUERY_ID_FIELD_NUMBER: _ClassVar[int]
    LEFT_FIELD_NUMBER: _ClassVar[int]
    RIGHT_FIELD_NUMBER: _ClassVar[int]
    TASK_FIELD_NUMBER: _ClassVar[int]
    CREATE_TIME_FIELD_NUMBER: _ClassVar[int]
    SIDE_BY_SIDE_FIELD_NUMBER: _ClassVar[int]
    query_id: str
    left: Clip
    right: Clip
    task: TaskInfo
    create_time: _timestamp_pb2.Timestamp
    side_by_side: Clip
    def __init__(self, query_id: _Optional[str] = ..., left: _Optional[_Union[Clip, _Mapping]] = ..., right: _Optional[_Union[Clip, _Mapping]] = ..., task: _Optional[_Union[TaskInfo, _Mapping]] = ..., create_time: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., side_by_side: _Optional[_Union[Clip, _Mapping]] = ...) -> None: ...

class LeaseQueryRequest(_message.Message):
    __slots__ = ("wait",)
    WAIT_FIELD_NUMBER: _ClassVar[int]
    wait: _duration_pb2.Duration
    def __init__(self, wait: _Optional[_Union[datetime.timedelta, _duration_pb2.Duration, _Mapping]] = ...) -> None: ...

class LeaseQueryResponse(_message.Message):
    __slots__ = ("query", "lease_expire_time", "retry_after")
    QUERY_FIELD_NUMBER: _ClassVar[int]
    LEASE_EXPIRE_TIME_FIELD_NUMBER: _ClassVar[int]
    RETRY_AFTER_FIELD_NUMBER: _ClassVar[int]
    query: Query
    lease_expire_time: _timestamp_pb2.Timestamp
    retry_after: _duration_pb2.Duration
    def __init__(self, query: _Optional[_Union[Query, _Mapping]] = ..., lease_expire_time: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., retry_after: _Optional[_Union[datetime.timedelta, _duration_pb2.Duration, _Mapping]] = ...) -> None: ...

class GetClipRequest(_message.Message):
    __slots__ = ("clip_id",)
    CLIP_ID_FIELD_NUMBER: _ClassVar[int]
    clip_id: str
    def __init__(self, clip_id: _Optional[str] = ...) -> None: ...

class GetClipResponse(_message.Message):
    __slots__ = ("clip", "data", "offset")
    CLIP_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    OFFSET_FIELD_NUMBER: _ClassVar[int]
    clip: Clip
    data: bytes
    offset: int
    def __init__(self, clip: _Optional[_Union[Clip, _Mapping]] = ..., data: _Optional[bytes] = ..., offset: _Optional[int] = ...) -> None: ...

class SubmitLabelRequest(_message.Message):
    __slots__ = ("query_id", "choice", "request_id")
    QUERY_ID_FIELD_NUMBER: _ClassVar[int]
    CHOICE_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    query_id: str
    choice: Choice
    request_id: str
    def __init__(self, query_id: _Optional[str] = ..., choice: _Optional[_Union[Choice, str]] = ..., request_id: _Optional[str] = ...) -> None: ...

class Label(_message.Message):
    __slots__ = ("seq", "query_id", "request_id", "choice", "labeler_id", "left_segment_id", "right_segment_id", "create_time")
    SEQ_FIELD_NUMBER: _ClassVar[int]
    QUERY_ID_FIELD_NUMBER: _ClassVar[int]
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    CHOICE_FIELD_NUMBER: _ClassVar[int]
    LABELER_ID_FIELD_NUMBER: _ClassVar[int]
    LEFT_SEGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    RIGHT_SEGMENT_ID_FIELD_NUMBER: _ClassVar[int]
    CREATE_TIME_FIELD_NUMBER: _ClassVar[int]
    seq: int
    query_id: str
    request_id: str
    choice: Choice
    labeler_id: str
    left_segment_id: str
    right_segment_id: str
    create_time: _timestamp_pb2.Timestamp
    def __init__(self, seq: _Optional[int] = ..., query_id: _Optional[str] = ..., request_id: _Optional[str] = ..., choice: _Optional[_Union[Choice, str]] = ..., labeler_id: _Optional[str] = ..., left_segment_id: _Optional[str] = ..., right_segment_id: _Optional[str] = ..., create_time: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ...) -> None: ...

class SubmitLabelResponse(_message.Message):
    __slots__ = ("label", "duplicate")
    LABEL_FIELD_NUMBER: _ClassVar[int]
    DUPLICATE_FIELD_NUMBER: _ClassVar[int]
    label: Label
    duplicate: bool
    def __init__(self, label: _Optional[_Union[Label, _Mapping]] = ..., duplicate: _Optional[bool] = ...) -> None: ...

class ReleaseLeaseRequest(_message.Message):
    __slots__ = ("query_id",)
    QUERY_ID_FIELD_NUMBER: _ClassVar[int]
    query_id: str
    def __init__(self, query_id: _Optional[str] = ...) -> None: ...

class ReleaseLeaseResponse(_message.Message):
    __slots__ = ("released",)
    RELEASED_FIELD_NUMBER: _ClassVar[int]
    released: bool
    def __init__(self, released: _Optional[bool] = ...) -> None: ...

class WatchQueriesRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class WatchQueriesResponse(_message.Message):
    __slots__ = ("available", "pending", "leased")
    AVAILABLE_FIELD_NUMBER: _ClassVar[int]
    PENDING_FIELD_NUMBER: _ClassVar[int]
    LEASED_FIELD_NUMBER: _ClassVar[int]
    available: int
    pending: int
    leased: int
    def __init__(self, available: _Optional[int] = ..., pending: _Optional[int] = ..., leased: _Optional[int] = ...) -> None: ...

class GetStatisticsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class LabelerStatistics(_message.Message):
    __slots__ = ("labeler_id", "labels", "leased", "first_label_time", "last_label_time", "labels_per_hour", "compared", "agreement")
    LABELER_ID_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    LEASED_FIELD_NUMBER: _ClassVar[int]
    FIRST_LABEL_TIME_FIELD_NUMBER: _ClassVar[int]
    LAST_LABEL_TIME_FIELD_NUMBER: _ClassVar[int]
    LABELS_PER_HOUR_FIELD_NUMBER: _ClassVar[int]
    COMPARED_FIELD_NUMBER: _ClassVar[int]
    AGREEMENT_FIELD_NUMBER: _ClassVar[int]
    labeler_id: str
    labels: int
    leased: int
    first_label_time: _timestamp_pb2.Timestamp
    last_label_time: _timestamp_pb2.Timestamp
    labels_per_hour: float
    compared: int
    agreement: float
    def __init__(self, labeler_id: _Optional[str] = ..., labels: _Optional[int] = ..., leased: _Optional[int] = ..., first_label_time: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., last_label_time: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ..., labels_per_hour: _Optional[float] = ..., compared: _Optional[int] = ..., agreement: _Optional[float] = ...) -> None: ...

class GetStatisticsResponse(_message.Message):
    __slots__ = ("pending", "leased", "labeled", "offered", "labels_per_second", "labels_per_query", "labelers", "agreement")
    PENDING_FIELD_NUMBER: _ClassVar[int]
    LEASED_FIELD_NUMBER: _ClassVar[int]
    LABELED_FIELD_NUMBER: _ClassVar[int]
    OFFERED_FIELD_NUMBER: _ClassVar[int]
    LABELS_PER_SECOND_FIELD_NUMBER: _ClassVar[int]
    LABELS_PER_QUERY_FIELD_NUMBER: _ClassVar[int]
    LABELERS_FIELD_NUMBER: _ClassVar[int]
    AGREEMENT_FIELD_NUMBER: _ClassVar[int]
    pending: int
    leased: int
    labeled: int
    offered: int
    labels_per_second: float
    labels_per_query: int
    labelers: _containers.RepeatedCompositeFieldContainer[LabelerStatistics]
    agreement: float
    def __init__(self, pending: _Optional[int] = ..., leased: _Optional[int] = ..., labeled: _Optional[int] = ..., offered: _Optional[int] = ..., labels_per_second: _Optional[float] = ..., labels_per_query: _Optional[int] = ..., labelers: _Optional[_Iterable[_Union[LabelerStatistics, _Mapping]]] = ..., agreement: _Optional[float] = ...) -> None: ...

class GetIdentityRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class GetIdentityResponse(_message.Message):
    __slots__ = ("labeler_id", "role")
    LABELER_ID_FIELD_NUMBER: _ClassVar[int]
    ROLE_FIELD_NUMBER: _ClassVar[int]
    labeler_id: str
    role: Role
    def __init__(self, labeler_id: _Optional[str] = ..., role: _Optional[_Union[Role, str]] = ...) -> None: ...

class ListLabelsRequest(_message.Message):
    __slots__ = ("page_size", "page_token")
    PAGE_SIZE_FIELD_NUMBER: _ClassVar[int]
    PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    page_size: int
    page_token: str
    def __init__(self, page_size: _Optional[int] = ..., page_token: _Optional[str] = ...) -> None: ...

class ListLabelsResponse(_message.Message):
    __slots__ = ("labels", "next_page_token")
    LABELS_FIELD_NUMBER: _ClassVar[int]
    NEXT_PAGE_TOKEN_FIELD_NUMBER: _ClassVar[int]
    labels: _containers.RepeatedCompositeFieldContainer[Label]
    next_page_token: str
    def __init__(self, labels: _Optional[_Iterable[_Union[Label, _Mapping]]] = ..., next_page_token: _Optional[str] = ...) -> None: ...

class GetServerInfoRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class GetServerInfoResponse(_message.Message):
    __slots__ = ("max_message_bytes", "max_concurrent_rpcs", "per_token_concurrent_rpcs", "lease_duration", "clip_chunk_bytes", "labels_per_query", "clip_media_types")
    MAX_MESSAGE_BYTES_FIELD_NUMBER: _ClassVar[int]
    MAX_CONCURRENT_RPCS_FIELD_NUMBER: _ClassVar[int]
    PER_TOKEN_CONCURRENT_RPCS_FIELD_NUMBER: _ClassVar[int]
    LEASE_DURATION_FIELD_NUMBER: _ClassVar[int]
    CLIP_CHUNK_BYTES_FIELD_NUMBER: _ClassVar[int]
    LABELS_PER_QUERY_FIELD_NUMBER: _ClassVar[int]
    CLIP_MEDIA_TYPES_FIELD_NUMBER: _ClassVar[int]
    max_message_bytes: int
    max_concurrent_rpcs: int
    per_token_concurrent_rpcs: int
    lease_duration: _duration_pb2.Duration
    clip_chunk_bytes: int
    labels_per_query: int
    clip_media_types: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, max_message_bytes: _Optional[int] = ..., max_concurrent_rpcs: _Optional[int] = ..., per_token_concurrent_rpcs: _Optional[int] = ..., lease_duration: _Optional[_Union[datetime.timedelta, _duration_pb2.Duration, _Mapping]] = ..., clip_chunk_bytes: _Optional[int] = ..., labels_per_query: _Optional[int] = ..., clip_media_types: _Optional[_Iterable[str]] = ...) -> None: ...

class GetPolicyClipRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class GetPolicyClipResponse(_message.Message):
    __slots__ = ("clip", "query_id", "create_time")
    CLIP_FIELD_NUMBER: _ClassVar[int]
    QUERY_ID_FIELD_NUMBER: _ClassVar[int]
    CREATE_TIME_FIELD_NUMBER: _ClassVar[int]
    clip: Clip
    query_id: str
    create_time: _timestamp_pb2.Timestamp
    def __init__(self, clip: _Optional[_Union[Clip, _Mapping]] = ..., query_id: _Optional[str] = ..., create_time: _Optional[_Union[datetime.datetime, _timestamp_pb2.Timestamp, _Mapping]] = ...) -> None: ...
