"""OpenAPI documentation of the JSON form of the protobuf messages, derived from their descriptors."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from google.protobuf.message import Message

from flowdance_client import codec
from flowdance_client.proto import common_pb2

TENSOR_SCHEMA: dict[str, Any] = {
    "type": "object",
    "description": "An n-d array. Give exactly one of data (flat C-order or nested list of numbers) "
    "or b64 (base64 of the raw little-endian bytes). Answers always use a flat data list.",
    "required": ["dtype", "shape"],
    "properties": {
        "dtype": {"type": "string", "enum": list(codec.WIRE_DTYPES)},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "data": {"type": "array", "items": {}},
        "b64": {"type": "string", "format": "byte"},
    },
}


def _ref(name: str) -> dict[str, str]:
    return {"$ref": f"#/components/schemas/{name}"}


def message_schema(message_cls: type[Message]) -> dict[str, Any]:
    """The JSON schema of a message's JSON form: its fields by name, Tensor fields as Tensor."""
    properties: dict[str, Any] = {}
    for field in message_cls.DESCRIPTOR.fields:
        if field.message_type is common_pb2.Tensor.DESCRIPTOR:
            item: dict[str, Any] = _ref("Tensor")
        else:
            item = {"type": codec.JSON_SCALARS[field.type]}
            if field.type == field.TYPE_BYTES:
                item["format"] = "byte"
        properties[field.name] = {"type": "array", "items": item} if field.is_repeated else item
    return {"type": "object", "title": message_cls.DESCRIPTOR.name, "properties": properties}


def body(message_cls: type[Message], *, extra_media: dict[str, Any] | None = None) -> dict[str, Any]:
    """``openapi_extra`` for a route whose body is ``message_cls`` as JSON or protobuf."""
    content = {
        codec.JSON: {"schema": _ref(message_cls.DESCRIPTOR.name)},
        codec.PROTOBUF: {"schema": {"type": "string", "format": "binary", "description": f"flowdance.{message_cls.DESCRIPTOR.name}"}},
    }
    content.update(extra_media or {})
    return {"requestBody": {"required": True, "content": content}}


def message_answer(message_cls: type[Message], description: str | None = None) -> dict[str, Any]:
    """One response whose body is ``message_cls`` as JSON or protobuf."""
    return {
        "description": description or f"flowdance.{message_cls.DESCRIPTOR.name}, in the request's media type",
        "content": {
            codec.JSON: {"schema": _ref(message_cls.DESCRIPTOR.name)},
            codec.PROTOBUF: {"schema": {"type": "string", "format": "binary"}},
        },
    }


def errors(*statuses: int) -> dict[int | str, Any]:
    """``responses`` entries of error statuses, each a flowdance.Error."""
    return {status: message_answer(common_pb2.Error, "flowdance.Error") for status in statuses}


def answers(message_cls: type[Message], *statuses: int) -> dict[int | str, Any]:
    """``responses`` for a route answering ``message_cls``, with its error statuses."""
    return {200: message_answer(message_cls), **errors(*statuses)}


def install(app: FastAPI, messages: list[type[Message]], open_paths: frozenset[str] | None = None) -> None:
    """Adds the JSON schemas of ``messages`` (and Tensor, Error) to the app's OpenAPI components.
    ``open_paths``: with an API key, every other path is documented as needing the bearer token
    (so /docs has an Authorize button); None: no API key."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            components["Tensor"] = TENSOR_SCHEMA
            for message_cls in [common_pb2.Error, common_pb2.Health, *messages]:
                components[message_cls.DESCRIPTOR.name] = message_schema(message_cls)
            if open_paths is not None:
                schema["components"]["securitySchemes"] = {"bearerAuth": {"type": "http", "scheme": "bearer", "description": "the service's API key"}}
                schema["security"] = [{"bearerAuth": []}]
                for path, operations in schema.get("paths", {}).items():
                    if path in open_paths:
                        for operation in operations.values():
                            operation["security"] = []
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi
