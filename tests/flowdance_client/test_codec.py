"""The wire codec against bytes and JSON written out by hand."""

from __future__ import annotations

import base64
import struct

import numpy as np
import pytest

from flowdance_client import codec
from flowdance_client.proto import common_pb2, reward_pb2


def test_tensor_proto_holds_little_endian_c_order_bytes():
    array = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]], dtype=np.float32)
    msg = codec.tensor_to_proto(array)
    assert msg.dtype == "float32" and list(msg.shape) == [2, 3]
    assert msg.data == struct.pack("<6f", 1.0, 2.0, 3.0, 4.0, 5.0, 6.5)
    parsed = common_pb2.Tensor.FromString(msg.SerializeToString())
    np.testing.assert_array_equal(codec.tensor_from_proto(parsed, "x"), array)


def test_fortran_ordered_and_big_endian_arrays_are_sent_in_c_order_little_endian():
    array = np.asfortranarray(np.arange(6, dtype=">i8").reshape(2, 3))
    msg = codec.tensor_to_proto(array)
    assert msg.data == struct.pack("<6q", 0, 1, 2, 3, 4, 5)


def test_json_tensor_accepts_flat_nested_and_base64_data():
    flat = codec.tensor_from_json({"dtype": "uint8", "shape": [2, 2], "data": [1, 2, 3, 255]}, "t")
    nested = codec.tensor_from_json({"dtype": "uint8", "shape": [2, 2], "data": [[1, 2], [3, 255]]}, "t")
    raw = codec.tensor_from_json({"dtype": "uint8", "shape": [2, 2], "b64": base64.b64encode(bytes([1, 2, 3, 255])).decode()}, "t")
    for array in (flat, nested, raw):
        assert array.dtype == np.uint8
        np.testing.assert_array_equal(array, [[1, 2], [3, 255]])
    assert codec.tensor_to_json(np.array([[1.5], [2.0]], np.float16)) == {"dtype": "float16", "shape": [2, 1], "data": [1.5, 2.0]}


@pytest.mark.parametrize(
    "obj,message",
    [
        ({"dtype": "uint8", "shape": [2], "data": [1, 256]}, "outside the uint8 range"),
        ({"dtype": "uint8", "shape": [2], "data": [1, 2.5]}, "whole numbers"),
        ({"dtype": "float32", "shape": [3], "data": [1, 2]}, "has 2 values but shape [3] needs 3"),
        ({"dtype": "float32", "shape": [2, 2], "data": [[1, 2], [3]]}, "(nested) list of numbers"),
        ({"dtype": "float32", "shape": [1], "data": ["a"]}, "list of numbers"),
        ({"dtype": "float32", "shape": [-1], "data": []}, "non-negative integers"),
        ({"dtype": "bool", "shape": [1], "data": [1]}, "dtype must be one of"),
        ({"dtype": "float32", "shape": [1], "data": [1], "b64": "AAAAAA=="}, "exactly one of 'data'"),
        ({"dtype": "float32", "shape": [1], "b64": "%%"}, "not valid base64"),
    ],
)
def test_malformed_json_tensors_are_named_in_the_error(obj, message):
    with pytest.raises(codec.WireFormatError, match="^t") as error:
        codec.tensor_from_json(obj, "t")
    assert message in str(error.value)


def test_proto_tensor_with_the_wrong_byte_count_is_refused():
    msg = common_pb2.Tensor(dtype="float32", shape=[2], data=b"\x00" * 7)
    with pytest.raises(codec.WireFormatError, match="flows has 7 bytes of data but dtype float32 and shape \\[2\\] need 8"):
        codec.tensor_from_proto(msg, "flows")


@pytest.mark.parametrize("media", [codec.PROTOBUF, codec.JSON])
def test_messages_round_trip_with_tensors_lists_scalars_and_bytes(media):
    values = {
        "track_id": "abc",
        "frames": 181,
        "bpm": 100.5,
        "beats": [0, 36, 72],
        "embeddings": np.arange(6, dtype=np.float32).reshape(3, 2),
    }
    decoded = codec.decode(codec.encode(values, reward_pb2.TrackInfo, media), reward_pb2.TrackInfo, media)
    assert decoded["track_id"] == "abc" and decoded["frames"] == 181 and decoded["bpm"] == 100.5
    assert list(decoded["beats"]) == [0, 36, 72]
    np.testing.assert_array_equal(decoded["embeddings"], values["embeddings"])
    upload = codec.decode(codec.encode({"audio": b"\x00RIFF", "filename": "a.wav"}, reward_pb2.TrackUpload, media), reward_pb2.TrackUpload, media)
    assert upload == {"audio": b"\x00RIFF", "filename": "a.wav"}


def test_json_bytes_field_is_base64_and_scalars_are_type_checked():
    body = codec.encode({"audio": b"\x01\x02"}, reward_pb2.TrackUpload, codec.JSON)
    assert body == b'{"audio": "AQI="}'
    with pytest.raises(codec.WireFormatError, match="track_frames\\[1\\] must be a JSON integer"):
        codec.decode(b'{"track_frames": [1, "2"]}', reward_pb2.RewardRequest, codec.JSON)
    with pytest.raises(codec.WireFormatError, match="return_embeddings must be a JSON boolean"):
        codec.decode(b'{"return_embeddings": 1}', reward_pb2.RewardRequest, codec.JSON)


def test_media_type_ignores_parameters_and_case():
    assert codec.media_type("Application/JSON; charset=utf-8") == codec.JSON
    assert codec.media_type(None) is None
