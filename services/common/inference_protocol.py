"""Tensors of the Open Inference Protocol (KServe v2) over HTTP: JSON bodies and the binary tensor
data extension, decoded and encoded as pure functions (no FastAPI), so that routers and tests share
one codec and a body can be decoded in a worker process.

Request body: a JSON header ``{"id", "parameters", "inputs": [{"name", "shape", "datatype", "data"
| "parameters": {"binary_data_size": n}}], "outputs": [{"name", "parameters": {"binary_data"}}]}``,
followed, when the ``Inference-Header-Content-Length`` header gives the JSON's length, by the raw
little-endian row-major bytes of each binary input in the order of ``inputs``. The answer has the
same layout. Every size is checked against what was actually sent before anything is allocated,
so a declared shape cannot make the server reserve memory.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

HEADER_LENGTH = "Inference-Header-Content-Length"
JSON_MEDIA = "application/json"
BINARY_MEDIA = "application/octet-stream"
# Datatype names of the protocol -> numpy; BYTES (length-prefixed strings) and BF16 are not served.
DATATYPES: dict[str, np.dtype] = {
    name: np.dtype(dtype).newbyteorder("<")
    for name, dtype in {
        "BOOL": np.bool_, "UINT8": np.uint8, "UINT16": np.uint16, "UINT32": np.uint32, "UINT64": np.uint64,
        "INT8": np.int8, "INT16": np.int16, "INT32": np.int32, "INT64": np.int64,
        "FP16": np.float16, "FP32": np.float32, "FP64": np.float64,
    }.items()
}
# No model here takes more dimensions; a cap keeps error messages and shape products small.
MAX_DIMS = 8


class ProtocolError(Exception):
    """A request the protocol refuses (answered 400 with ``{"error": message}``). Only the message
    is stored, so that it pickles back from a worker process unchanged."""


@dataclass(frozen=True)
class Tensor:
    """One decoded input: ``array`` already has ``shape`` and the numpy dtype of ``datatype``."""

    name: str
    datatype: str
    array: np.ndarray


@dataclass(frozen=True)
class InferRequest:
    """A decoded inference request. ``outputs``: requested output name -> binary or not, in order;
    None when the request names none (then every output, binary when ``binary_output``)."""

    inputs: list[Tensor]
    outputs: dict[str, bool] | None
    binary_output: bool
    id: str | None = None
    parameters: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TensorSpec:
    """A model's tensor as metadata lists it: shape with -1 for any size (the batch dim first).
    ``accepts``: datatypes taken for it besides ``datatype`` (cast by the model's own checks);
    ``optional``: the model's own checks say which combinations of optional inputs it needs."""

    name: str
    datatype: str
    shape: tuple[int, ...]
    accepts: tuple[str, ...] = ()
    optional: bool = False

    def metadata(self) -> dict[str, Any]:
        return {"name": self.name, "datatype": self.datatype, "shape": list(self.shape)}

    def check(self, tensor: Tensor) -> None:
        """ProtocolError naming the tensor unless its datatype and shape fit this spec."""
        if tensor.datatype != self.datatype and tensor.datatype not in self.accepts:
            allowed = " or ".join((self.datatype, *self.accepts))
            raise ProtocolError(f"input {self.name!r} must have datatype {allowed}, got {tensor.datatype}")
        shape = tensor.array.shape
        if len(shape) != len(self.shape) or any(want not in (-1, got) for want, got in zip(self.shape, shape)):
            raise ProtocolError(f"input {self.name!r} must have shape {list(self.shape)} (-1: any size), got {list(shape)}")


def datatype_of(array: np.ndarray) -> str:
    """The protocol's datatype name of a numpy array; ProtocolError for dtypes it has none for."""
    for name, dtype in DATATYPES.items():
        if array.dtype == dtype:  # == ignores byte order, so native and little-endian both match
            return name
    raise ProtocolError(f"dtype {array.dtype} has no Open Inference Protocol datatype served here")


def _object(value: Any, what: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ProtocolError(f"{what} must be a JSON object, got {type(value).__name__}")
    return value


def _shape(value: Any, name: str) -> tuple[int, ...]:
    if not isinstance(value, list) or len(value) > MAX_DIMS or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in value):
        raise ProtocolError(f"input {name!r}: shape must be a list of at most {MAX_DIMS} non-negative integers, got {json.dumps(value)[:80]}")
    return tuple(value)


def _input(entry: Any, binary: memoryview, offset: int) -> tuple[Tensor, int]:
    """One input of the header and the offset of the next binary blob."""
    entry = _object(entry, "each of inputs")
    name = entry.get("name")
    if not isinstance(name, str) or not name:
        raise ProtocolError("each input needs a name (a non-empty string)")
    datatype = entry.get("datatype")
    if datatype not in DATATYPES:
        raise ProtocolError(f"input {name!r}: datatype {datatype!r} is not served; use one of {', '.join(DATATYPES)}")
    dtype = DATATYPES[datatype]
    shape = _shape(entry.get("shape"), name)
    count = math.prod(shape)  # Python ints: a huge declared shape is just a big number, never an allocation
    parameters = _object(entry.get("parameters", {}), f"input {name!r}: parameters")
    size = parameters.get("binary_data_size")
    if size is not None:
        if not isinstance(size, int) or isinstance(size, bool) or size < 0:
            raise ProtocolError(f"input {name!r}: binary_data_size must be a non-negative integer, got {size!r}")
        if "data" in entry:
            raise ProtocolError(f"input {name!r} has both data and binary_data_size; send one")
        if size != count * dtype.itemsize:
            raise ProtocolError(f"input {name!r}: binary_data_size is {size} bytes, but shape {list(shape)} of {datatype} needs {count * dtype.itemsize}")
        if offset + size > len(binary):
            raise ProtocolError(f"input {name!r}: binary_data_size {size} goes past the {len(binary) - offset} bytes of binary data left in the body")
        # A copy, so the array is writable and does not pin the whole body.
        array = np.frombuffer(binary[offset : offset + size], dtype=dtype).reshape(shape).astype(dtype.newbyteorder("="))
        return Tensor(name, datatype, array), offset + size
    if "data" not in entry:
        raise ProtocolError(f"input {name!r} has no data (and no binary_data_size)")
    array = _json_array(entry["data"], dtype.newbyteorder("="), name, datatype)
    if array.size != count:
        raise ProtocolError(f"input {name!r}: data holds {array.size} values, but shape {list(shape)} needs {count}")
    return Tensor(name, datatype, array.reshape(shape)), offset


def _json_array(data: Any, dtype: np.dtype, name: str, datatype: str) -> np.ndarray:
    """JSON ``data`` (flat or nested numbers) as ``dtype``; integers are range-checked, since numpy
    would wrap 300 to 44 in UINT8 without a word."""
    try:
        if dtype.kind not in "iu":
            return np.asarray(data, dtype=dtype)
        raw = np.asarray(data)  # int64 for JSON integers, float64 or object for anything else
        if raw.size and raw.dtype.kind not in "iub":
            raise ProtocolError(f"input {name!r}: data of {datatype} must be integers")
        info = np.iinfo(dtype)
        if raw.size and (int(raw.min()) < info.min or int(raw.max()) > info.max):
            raise ProtocolError(f"input {name!r}: data has values outside {datatype}'s range {info.min}..{info.max}")
        return raw.astype(dtype)
    except (ValueError, TypeError, OverflowError) as exc:
        raise ProtocolError(f"input {name!r}: data is not an array of {datatype} numbers ({exc})") from None


def decode_request(body: bytes, header_length: int | None = None) -> InferRequest:
    """The inference request of ``body``; ``header_length`` is the Inference-Header-Content-Length
    (None: the body is all JSON). ProtocolError saying what is wrong."""
    if header_length is not None and not 0 < header_length <= len(body):
        raise ProtocolError(f"{HEADER_LENGTH} is {header_length}, but the body has {len(body)} bytes")
    split = len(body) if header_length is None else header_length
    try:
        header = json.loads(body[:split])
    except (ValueError, RecursionError) as exc:  # RecursionError: JSON nested too deep for the parser
        raise ProtocolError(f"the inference request header is not valid JSON: {str(exc)[:200]}") from None
    header = _object(header, "the inference request")
    entries = header.get("inputs")
    if not isinstance(entries, list) or not entries:
        raise ProtocolError("the inference request needs inputs: a non-empty list")
    binary, offset, inputs = memoryview(body)[split:], 0, []
    for entry in entries:
        tensor, offset = _input(entry, binary, offset)
        inputs.append(tensor)
    if offset != len(binary):
        raise ProtocolError(f"the body has {len(binary)} bytes of binary data, but the inputs' binary_data_size add up to {offset}")
    names = [t.name for t in inputs]
    if len(set(names)) != len(names):
        raise ProtocolError(f"inputs repeat a name: {names}")
    parameters = _object(header.get("parameters", {}), "parameters")
    binary_output = parameters.get("binary_data_output", False)
    if not isinstance(binary_output, bool):
        raise ProtocolError(f"parameters.binary_data_output must be true or false, got {binary_output!r}")
    outputs = None
    if "outputs" in header:
        if not isinstance(header["outputs"], list):
            raise ProtocolError("outputs must be a list of {name, parameters}")
        outputs = {}
        for entry in header["outputs"]:
            entry = _object(entry, "each of outputs")
            name = entry.get("name")
            if not isinstance(name, str) or not name or name in outputs:
                raise ProtocolError(f"each output needs a name (a non-empty string, not repeated), got {name!r}")
            wanted = _object(entry.get("parameters", {}), f"output {name!r}: parameters")
            if wanted.get("classification"):
                raise ProtocolError(f"output {name!r}: the classification extension is not served")
            binary_data = wanted.get("binary_data", binary_output)
            if not isinstance(binary_data, bool):
                raise ProtocolError(f"output {name!r}: parameters.binary_data must be true or false, got {binary_data!r}")
            outputs[name] = binary_data
    request_id = header.get("id")
    if request_id is not None and not isinstance(request_id, str):
        raise ProtocolError(f"id must be a string, got {type(request_id).__name__}")
    return InferRequest(inputs=inputs, outputs=outputs, binary_output=binary_output, id=request_id, parameters=parameters)


def match_inputs(inputs: list[Tensor], specs: tuple[TensorSpec, ...], model: str) -> dict[str, np.ndarray]:
    """name -> array of a request's inputs, each checked against its spec; ProtocolError for an
    input the model does not have, or a required one missing."""
    by_name = {spec.name: spec for spec in specs}
    for tensor in inputs:
        if tensor.name not in by_name:
            raise ProtocolError(f"model {model!r} has no input {tensor.name!r}; its inputs are {', '.join(by_name)}")
        by_name[tensor.name].check(tensor)
    given = {t.name: t.array for t in inputs}
    missing = [spec.name for spec in specs if not spec.optional and spec.name not in given]
    if missing:
        raise ProtocolError(f"model {model!r} needs input {', '.join(map(repr, missing))}")
    return given


def select_outputs(request: InferRequest, specs: tuple[TensorSpec, ...], model: str) -> list[tuple[str, bool]]:
    """(name, binary) of the outputs to answer, in the request's order (every output in the
    model's order when it names none); ProtocolError for a name the model does not have."""
    names = [spec.name for spec in specs]
    if request.outputs is None:
        return [(name, request.binary_output) for name in names]
    unknown = [name for name in request.outputs if name not in names]
    if unknown:
        raise ProtocolError(f"model {model!r} has no output {unknown[0]!r}; its outputs are {', '.join(names)}")
    return list(request.outputs.items())


def encode_response(model_name: str, model_version: str, outputs: list[tuple[str, np.ndarray, bool]], request_id: str | None = None) -> tuple[bytes, int | None]:
    """The answer body of (name, array, binary) outputs and its JSON header's length (None when no
    output is binary: then the body is all JSON, as a client that asked for no binary expects)."""
    header: dict[str, Any] = {"model_name": model_name, "model_version": model_version, "outputs": []}
    if request_id is not None:
        header["id"] = request_id
    blobs = []
    for name, array, binary in outputs:
        datatype = datatype_of(array)
        entry: dict[str, Any] = {"name": name, "datatype": datatype, "shape": list(array.shape)}
        if binary:
            blob = np.ascontiguousarray(array, dtype=DATATYPES[datatype]).tobytes()
            entry["parameters"] = {"binary_data_size": len(blob)}
            blobs.append(blob)
        else:
            # Flat, row-major, as the spec allows; tolist() gives float32 values exactly as doubles.
            entry["data"] = array.reshape(-1).tolist()
        header["outputs"].append(entry)
    text = json.dumps(header, separators=(",", ":")).encode()
    if not blobs:
        return text, None
    return b"".join([text, *blobs]), len(text)
