"""numpy arrays <-> the wire forms of ``flowdance.Tensor`` and of whole messages.

Two media types carry the same fields: ``application/x-protobuf`` (the messages in ``proto/``)
and ``application/json``, where a tensor is ``{"dtype", "shape", "data"}`` with ``data`` a flat
(C order) or nested list, or ``{"dtype", "shape", "b64"}`` with the raw little-endian bytes in
base64. This module has no HTTP or server imports, so the clients use it too.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from typing import Any

import numpy as np
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import DecodeError, Message

from flowdance_client.proto import common_pb2

PROTOBUF = "application/x-protobuf"
JSON = "application/json"
MEDIA_TYPES = (PROTOBUF, JSON)

WIRE_DTYPES = ("uint8", "float16", "float32", "float64", "int64")
_INT_RANGES = {"uint8": (0, 255), "int64": (-(2**63), 2**63 - 1)}
_SCALAR_RANGES = {FieldDescriptor.TYPE_INT64: _INT_RANGES["int64"], FieldDescriptor.TYPE_UINT32: (0, 2**32 - 1)}
# numpy refuses (or overflows on) shapes beyond these, long before the body limit matters.
MAX_DIMS = 8
MAX_ELEMENTS = 2**36
_TENSOR = common_pb2.Tensor.DESCRIPTOR
# JSON type of each protobuf scalar type the messages use.
JSON_SCALARS = {
    FieldDescriptor.TYPE_STRING: "string",
    FieldDescriptor.TYPE_BYTES: "string",
    FieldDescriptor.TYPE_BOOL: "boolean",
    FieldDescriptor.TYPE_INT64: "integer",
    FieldDescriptor.TYPE_UINT32: "integer",
    FieldDescriptor.TYPE_DOUBLE: "number",
}


class WireFormatError(ValueError):
    """A field or tensor that cannot be decoded; the message names the field."""


class MalformedBodyError(WireFormatError):
    """A body that is not a message at all (broken protobuf, not JSON, not an object)."""


def media_type(content_type: str | None) -> str | None:
    """The bare media type of a Content-Type header ("application/json; charset=utf-8" -> json)."""
    if not content_type:
        return None
    return content_type.split(";", 1)[0].strip().lower()


def _check_shape(shape: Any, field: str) -> tuple[int, ...]:
    if not isinstance(shape, (list, tuple)) or not all(
        isinstance(d, (int, np.integer)) and not isinstance(d, bool) and d >= 0 for d in shape
    ):
        raise WireFormatError(f"{field}.shape must be a list of non-negative integers, got {shape!r}"[:300])
    if len(shape) > MAX_DIMS:
        raise WireFormatError(f"{field}.shape has {len(shape)} dimensions; at most {MAX_DIMS}")
    # Zero-sized dimensions count as 1, so that [2**62, 2**62, 0] cannot slip past as "0 elements".
    if math.prod(max(int(d), 1) for d in shape) > MAX_ELEMENTS:
        raise WireFormatError(f"{field}.shape {list(shape)} is too large (more than {MAX_ELEMENTS} elements)"[:300])
    return tuple(int(d) for d in shape)


def _check_dtype(dtype: Any, field: str) -> np.dtype:
    if dtype not in WIRE_DTYPES:
        raise WireFormatError(
            f"{field}.dtype must be one of {', '.join(WIRE_DTYPES)}, got {dtype!r}"
        )
    return np.dtype(dtype).newbyteorder("<")


def _from_bytes(raw: bytes, dtype: str, shape: tuple[int, ...], field: str) -> np.ndarray:
    wire = _check_dtype(dtype, field)
    expected = math.prod(shape) * wire.itemsize
    if len(raw) != expected:
        raise WireFormatError(
            f"{field} has {len(raw)} bytes of data but dtype {dtype} and shape {list(shape)} "
            f"need {expected}"
        )
    return np.frombuffer(raw, dtype=wire).astype(np.dtype(dtype), copy=True).reshape(shape)


def tensor_to_proto(array: np.ndarray, out: common_pb2.Tensor | None = None) -> common_pb2.Tensor:
    """Fill ``out`` (or a new Tensor) with ``array``; the dtype must be one of WIRE_DTYPES."""
    array = np.asarray(array)
    name = array.dtype.name
    wire = _check_dtype(name, "tensor")
    msg = out if out is not None else common_pb2.Tensor()
    msg.dtype = name
    msg.shape[:] = list(array.shape)
    msg.data = np.ascontiguousarray(array, dtype=wire).tobytes()
    return msg


def tensor_from_proto(msg: common_pb2.Tensor, field: str) -> np.ndarray:
    """The array a Tensor message holds; WireFormatError names ``field`` when it is malformed."""
    return _from_bytes(msg.data, msg.dtype, _check_shape(list(msg.shape), field), field)


def tensor_to_json(array: np.ndarray) -> dict[str, Any]:
    """``{"dtype", "shape", "data"}`` with ``data`` the flat C-order list of values."""
    array = np.asarray(array)
    _check_dtype(array.dtype.name, "tensor")
    return {"dtype": array.dtype.name, "shape": list(array.shape), "data": array.ravel().tolist()}


def tensor_from_json(obj: Any, field: str) -> np.ndarray:
    """The array of a JSON tensor (``data`` flat or nested, or ``b64`` raw bytes)."""
    if not isinstance(obj, dict):
        raise WireFormatError(f"{field} must be an object with dtype, shape and data")
    dtype = obj.get("dtype")
    shape = _check_shape(obj.get("shape"), field)
    _check_dtype(dtype, field)
    if ("data" in obj) == ("b64" in obj):
        raise WireFormatError(f"{field} needs exactly one of 'data' (a list) or 'b64' (base64 bytes)")
    if "b64" in obj:
        try:
            raw = base64.b64decode(obj["b64"], validate=True)
        except (binascii.Error, TypeError, ValueError) as exc:
            raise WireFormatError(f"{field}.b64 is not valid base64: {exc}") from None
        return _from_bytes(raw, dtype, shape, field)
    try:
        wide = np.asarray(obj["data"])
    except (TypeError, ValueError, OverflowError, RecursionError) as exc:
        raise WireFormatError(f"{field}.data must be a (nested) list of numbers: {exc}"[:300]) from None
    if wide.size and wide.dtype.kind not in "biuf":
        raise WireFormatError(f"{field}.data must be a (nested) list of numbers")
    if wide.size != math.prod(shape):
        raise WireFormatError(
            f"{field}.data has {wide.size} values but shape {list(shape)} needs {math.prod(shape)}"
        )
    if dtype in _INT_RANGES and wide.size:
        # Checked before the cast, which would silently wrap or truncate.
        low, high = _INT_RANGES[dtype]
        if wide.dtype.kind == "f" and not np.all(np.isfinite(wide) & (wide == np.round(wide))):
            raise WireFormatError(f"{field}.data must hold whole numbers for dtype {dtype}")
        if wide.min() < low or wide.max() > high:
            raise WireFormatError(f"{field}.data has values outside the {dtype} range [{low}, {high}]")
    return wide.astype(dtype).reshape(shape)


def message_to_values(msg: Message) -> dict[str, Any]:
    """The set fields of a message as a dict; Tensor fields become arrays, repeated ones lists."""
    values: dict[str, Any] = {}
    for field, value in msg.ListFields():
        if field.message_type is _TENSOR:
            values[field.name] = tensor_from_proto(value, field.name)
        elif field.is_repeated:
            values[field.name] = list(value)
        else:
            values[field.name] = value
    return values


def values_to_message(values: dict[str, Any], message_cls: type[Message]) -> Message:
    """A ``message_cls`` with the given fields set; None values are left unset."""
    msg = message_cls()
    for name, value in values.items():
        if value is None:
            continue
        field = message_cls.DESCRIPTOR.fields_by_name[name]
        if field.message_type is _TENSOR:
            tensor_to_proto(value, getattr(msg, name))
        elif isinstance(value, (list, tuple, np.ndarray)):
            getattr(msg, name).extend(np.asarray(value).tolist())
        else:
            setattr(msg, name, value)
    return msg


def values_to_json(values: dict[str, Any], message_cls: type[Message]) -> dict[str, Any]:
    """The JSON object of a message: the same field names, tensors as JSON tensors."""
    out: dict[str, Any] = {}
    for name, value in values.items():
        if value is None:
            continue
        field = message_cls.DESCRIPTOR.fields_by_name[name]
        if field.message_type is _TENSOR:
            out[name] = tensor_to_json(value)
        elif isinstance(value, np.ndarray):
            out[name] = value.tolist()
        elif isinstance(value, (np.integer, np.floating)):
            out[name] = value.item()
        elif isinstance(value, bytes):
            out[name] = base64.b64encode(value).decode()
        else:
            out[name] = value
    return out


def json_to_values(obj: Any, message_cls: type[Message]) -> dict[str, Any]:
    """Inverse of values_to_json: unknown fields are an error, tensors become arrays."""
    if not isinstance(obj, dict):
        raise MalformedBodyError("the JSON body must be an object")
    fields = message_cls.DESCRIPTOR.fields_by_name
    unknown = sorted(set(obj) - set(fields))
    if unknown:
        raise WireFormatError(
            f"unknown field(s) {', '.join(unknown)}; {message_cls.DESCRIPTOR.name} has "
            f"{', '.join(fields)}"
        )
    values: dict[str, Any] = {}
    for name, value in obj.items():
        if value is None:
            continue
        field = fields[name]
        if field.message_type is _TENSOR:
            values[name] = tensor_from_json(value, name)
        elif field.is_repeated:
            if not isinstance(value, list):
                raise WireFormatError(f"{name} must be a list")
            values[name] = [_json_scalar(item, field, f"{name}[{i}]") for i, item in enumerate(value)]
        else:
            values[name] = _json_scalar(value, field, name)
    return values


def _json_scalar(value: Any, field: FieldDescriptor, where: str) -> Any:
    kind = JSON_SCALARS[field.type]
    if kind == "integer":
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind == "number":
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    elif kind == "boolean":
        ok = isinstance(value, bool)
    else:
        ok = isinstance(value, str)
    if not ok:
        raise WireFormatError(f"{where} must be a JSON {kind}, got {value!r}"[:300])
    if field.type in _SCALAR_RANGES:
        low, high = _SCALAR_RANGES[field.type]
        if not low <= value <= high:
            raise WireFormatError(f"{where} = {value} is outside the range [{low}, {high}]"[:300])
    if field.type == FieldDescriptor.TYPE_BYTES:
        try:
            return base64.b64decode(value, validate=True)
        except (binascii.Error, ValueError) as exc:
            raise WireFormatError(f"{where} must be base64: {exc}") from None
    return value


def encode(values: dict[str, Any], message_cls: type[Message], media: str) -> bytes:
    """Serialise ``values`` as ``message_cls`` in ``media`` (PROTOBUF or JSON)."""
    if media == PROTOBUF:
        return values_to_message(values, message_cls).SerializeToString()
    return json.dumps(values_to_json(values, message_cls), allow_nan=False).encode()


def decode(body: bytes, message_cls: type[Message], media: str) -> dict[str, Any]:
    """Parse a ``message_cls`` body of ``media`` into values; WireFormatError when malformed."""
    if media == PROTOBUF:
        try:
            return message_to_values(message_cls.FromString(body))
        except DecodeError as exc:
            raise MalformedBodyError(f"body is not a valid {message_cls.DESCRIPTOR.name} protobuf: {exc}") from None
    try:
        obj = json.loads(body)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MalformedBodyError(f"body is not valid JSON: {exc}") from None
    except RecursionError:
        raise MalformedBodyError("body is nested too deeply to parse; tensors need only as many levels as they have dimensions") from None
    except ValueError as exc:  # integers of more than 4300 digits
        raise MalformedBodyError(f"body is not usable JSON: {exc}"[:300]) from None
    return json_to_values(obj, message_cls)
