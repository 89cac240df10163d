from flowdance_client.proto import common_pb2 as _common_pb2
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class FlowRequest(_message.Message):
    __slots__ = ("frames_a", "frames_b", "dtype")
    FRAMES_A_FIELD_NUMBER: _ClassVar[int]
    FRAMES_B_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    frames_a: _common_pb2.Tensor
    frames_b: _common_pb2.Tensor
    dtype: str
    def __init__(self, frames_a: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., frames_b: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ..., dtype: _Optional[str] = ...) -> None: ...

class FlowResponse(_message.Message):
    __slots__ = ("flow",)
    FLOW_FIELD_NUMBER: _ClassVar[int]
    flow: _common_pb2.Tensor
    def __init__(self, flow: _Optional[_Union[_common_pb2.Tensor, _Mapping]] = ...) -> None: ...
