from flowdance_client.proto import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class RewardRequest(_message.Message):
    __slots__ = ("frames_a", "frames_b", "flows", "windows", "track_ids", "track_frames", "return_embeddings")
    FRAMES_A_FIELD_NUMBER: _ClassVar[int]
    FRAMES_B_FIELD_NUMBER: _ClassVar[int]
    FLOWS_FIELD_NUMBER: _ClassVar[int]
    WINDOWS_FIELD_NUMBER: _ClassVar[int]
    TRACK_IDS_FIELD_NUMBER: _ClassVar[int]
    TRACK_FRAMES_FIELD_NUMBER: _ClassVar[int]
    RETURN_EMBEDDINGS_FIELD_NUMBER: _ClassVar[int]
    frames_a: _common_pb2.Tensor
    frames_b: _common_pb2.Tensor
    flows: _common_pb2.Tensor
    windows: _common_pb2.Tensor
    track_ids: _containers.RepeatedScalarFieldContainer[str]
    track_frames: _containers.RepeatedScalarFieldContainer[int]
    return_embeddings: bool
    def __init__(self, frames_a: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., frames_b: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., flows: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., windows: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., track_ids: _Optional[_Iterable[str]] = ..., track_frames: _Optional[_Iterable[int]] = ..., return_embeddings: _Optional[bool] = ...) -> None: ...

class RewardResponse(_message.Message):
    __slots__ = ("similarity", "z_flow", "z_music", "h_flow", "h_music")
    SIMILARITY_FIELD_NUMBER: _ClassVar[int]
    Z_FLOW_FIELD_NUMBER: _ClassVar[int]
    Z_MUSIC_FIELD_NUMBER: _ClassVar[int]
    H_FLOW_FIELD_NUMBER: _ClassVar[int]
    H_MUSIC_FIELD_NUMBER: _ClassVar[int]
    similarity: _common_pb2.Tensor
    z_flow: _common_pb2.Tensor
    z_music: _common_pb2.Tensor
    h_flow: _common_pb2.Tensor
    h_music: _common_pb2.Tensor
    def __init__(self, similarity: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., z_flow: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., z_music: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., h_flow: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., h_music: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ...) -> None: ...

class StreamRequest(_message.Message):
    __slots__ = ("stream_ids", "frames", "previous", "previous_rows", "windows", "track_ids", "track_frames")
    STREAM_IDS_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    PREVIOUS_FIELD_NUMBER: _ClassVar[int]
    PREVIOUS_ROWS_FIELD_NUMBER: _ClassVar[int]
    WINDOWS_FIELD_NUMBER: _ClassVar[int]
    TRACK_IDS_FIELD_NUMBER: _ClassVar[int]
    TRACK_FRAMES_FIELD_NUMBER: _ClassVar[int]
    stream_ids: _containers.RepeatedScalarFieldContainer[str]
    frames: _common_pb2.Tensor
    previous: _common_pb2.Tensor
    previous_rows: _containers.RepeatedScalarFieldContainer[int]
    windows: _common_pb2.Tensor
    track_ids: _containers.RepeatedScalarFieldContainer[str]
    track_frames: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, stream_ids: _Optional[_Iterable[str]] = ..., frames: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., previous: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., previous_rows: _Optional[_Iterable[int]] = ..., windows: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., track_ids: _Optional[_Iterable[str]] = ..., track_frames: _Optional[_Iterable[int]] = ...) -> None: ...

class TrackUpload(_message.Message):
    __slots__ = ("audio", "filename")
    AUDIO_FIELD_NUMBER: _ClassVar[int]
    FILENAME_FIELD_NUMBER: _ClassVar[int]
    audio: bytes
    filename: str
    def __init__(self, audio: _Optional[bytes] = ..., filename: _Optional[str] = ...) -> None: ...

class TrackInfo(_message.Message):
    __slots__ = ("track_id", "frames", "bpm", "beats", "fps", "peaks", "filename", "feature_version", "embeddings")
    TRACK_ID_FIELD_NUMBER: _ClassVar[int]
    FRAMES_FIELD_NUMBER: _ClassVar[int]
    BPM_FIELD_NUMBER: _ClassVar[int]
    BEATS_FIELD_NUMBER: _ClassVar[int]
    FPS_FIELD_NUMBER: _ClassVar[int]
    PEAKS_FIELD_NUMBER: _ClassVar[int]
    FILENAME_FIELD_NUMBER: _ClassVar[int]
    FEATURE_VERSION_FIELD_NUMBER: _ClassVar[int]
    EMBEDDINGS_FIELD_NUMBER: _ClassVar[int]
    track_id: str
    frames: int
    bpm: float
    beats: _containers.RepeatedScalarFieldContainer[int]
    fps: float
    peaks: _containers.RepeatedScalarFieldContainer[int]
    filename: str
    feature_version: str
    embeddings: _common_pb2.Tensor
    def __init__(self, track_id: _Optional[str] = ..., frames: _Optional[int] = ..., bpm: _Optional[float] = ..., beats: _Optional[_Iterable[int]] = ..., fps: _Optional[float] = ..., peaks: _Optional[_Iterable[int]] = ..., filename: _Optional[str] = ..., feature_version: _Optional[str] = ..., embeddings: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ...) -> None: ...

class ModelInfo(_message.Message):
    __slots__ = ("fingerprint", "config_name", "feature_version", "window", "input_size", "embed_dim", "providers", "trained")
    FINGERPRINT_FIELD_NUMBER: _ClassVar[int]
    CONFIG_NAME_FIELD_NUMBER: _ClassVar[int]
    FEATURE_VERSION_FIELD_NUMBER: _ClassVar[int]
    WINDOW_FIELD_NUMBER: _ClassVar[int]
    INPUT_SIZE_FIELD_NUMBER: _ClassVar[int]
    EMBED_DIM_FIELD_NUMBER: _ClassVar[int]
    PROVIDERS_FIELD_NUMBER: _ClassVar[int]
    TRAINED_FIELD_NUMBER: _ClassVar[int]
    fingerprint: str
    config_name: str
    feature_version: str
    window: int
    input_size: int
    embed_dim: int
    providers: _containers.RepeatedScalarFieldContainer[str]
    trained: str
    def __init__(self, fingerprint: _Optional[str] = ..., config_name: _Optional[str] = ..., feature_version: _Optional[str] = ..., window: _Optional[int] = ..., input_size: _Optional[int] = ..., embed_dim: _Optional[int] = ..., providers: _Optional[_Iterable[str]] = ..., trained: _Optional[str] = ...) -> None: ...
