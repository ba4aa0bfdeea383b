"""Foxglove's JSON-schema rules, ported to Python: what Foxglove accepts on a JSON channel, independent of the writer.

Foxglove turns a channel's JSON schema into message datatypes with `parseJsonSchema` (package @foxglove/mcap-support,
file src/parseJsonSchema.ts); a schema it cannot parse makes it drop the channel. This is a port of that function's
rules, written from its TypeScript source, with the same error texts:

- the root, and every nested object (a property or an array's items of type "object"), must have "type": "object"
  and a "properties" object (the TS iterates `Object.entries(schema.properties)`: a missing one throws);
- a property with a "oneOf" list is accepted only when every alternative has a numeric "const" (an enum of
  uint32 constants); otherwise its "type" must be exactly one of the strings boolean, string, number, integer,
  object, array: a list (["integer", "string"]), "null", or no "type" at all (a "$ref") throws;
- a string's "contentEncoding" may only be absent or "base64" (then its value is base64-decoded into bytes);
- an array's "items" must have the type boolean, string (without contentEncoding), number, integer or object;
  arrays of arrays, and an array without "items", throw.

`parse_json_schema(schema, name)` returns (datatypes, postprocess) like the TS: datatypes maps each (nested) type
name to its fields, postprocess(value) base64-decodes the "base64" strings of a message in place and raises where
Foxglove's decoder would (bad base64). `FoxgloveSchemaError` carries the field path in its message.
"""

from __future__ import annotations

import base64
import binascii
from typing import Any, Callable

__all__ = ["FoxgloveSchemaError", "parse_json_schema"]


class FoxgloveSchemaError(ValueError):
    """Foxglove's parser would throw on this schema (or message): the message names the field path."""


def _dumps(value: Any) -> str:
    import json

    try:
        return json.dumps(value)
    except (TypeError, ValueError):
        return repr(value)


def _decode_base64(text: str, where: str) -> bytes:
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise FoxgloveSchemaError(f"Failed to decode base64 data for {where}") from None


def parse_json_schema(root: dict, root_type_name: str) -> tuple[dict[str, list[dict]], Callable[[Any], Any]]:
    """Parse `root` as Foxglove does; (datatypes, postprocess) or FoxgloveSchemaError."""
    datatypes: dict[str, list[dict]] = {}

    def add_fields(schema: Any, type_name: str, key_path: list[str]) -> Callable[[Any], Any]:
        steps: list[Callable[[dict], None]] = []
        fields: list[dict] = []
        if not isinstance(schema, dict) or schema.get("type") != "object":
            got = schema.get("type") if isinstance(schema, dict) else None
            raise FoxgloveSchemaError(f'Expected "type": "object" for schema {type_name}, got {_dumps(got)}')
        properties = schema.get("properties")
        if not isinstance(properties, dict):  # Object.entries(undefined) throws a TypeError
            raise FoxgloveSchemaError(f"Cannot convert undefined or null to object: schema {type_name} "
                                      f"({'.'.join(key_path) or 'root'}) has no properties")
        for field_name, field_schema in properties.items():
            path = ".".join(key_path + [field_name])
            if not isinstance(field_schema, dict):
                raise FoxgloveSchemaError(f"Unsupported type undefined for {path}")
            one_of = field_schema.get("oneOf")
            if isinstance(one_of, list):
                if all(isinstance(alt, dict) and isinstance(alt.get("const"), (int, float))
                       and not isinstance(alt.get("const"), bool) for alt in one_of):
                    for alt in one_of:
                        fields.append({"name": alt.get("title"), "type": "uint32", "isConstant": True,
                                       "value": alt["const"]})
                    fields.append({"name": field_name, "type": "uint32"})
                    continue
                raise FoxgloveSchemaError(f"Unsupported type for {path}: oneOf alternatives must have number values")
            ftype = field_schema.get("type")
            if ftype == "boolean":
                fields.append({"name": field_name, "type": "bool"})
            elif ftype == "string":
                encoding = field_schema.get("contentEncoding")
                if encoding is None and "contentEncoding" not in field_schema:
                    fields.append({"name": field_name, "type": "string"})
                elif encoding == "base64":
                    fields.append({"name": field_name, "type": "uint8", "isArray": True})

                    def decode(value: dict, name=field_name, where=path) -> None:
                        if isinstance(value.get(name), str):
                            value[name] = _decode_base64(value[name], where)

                    steps.append(decode)
                else:
                    raise FoxgloveSchemaError(f"Unsupported contentEncoding {_dumps(encoding)} in {path}")
            elif ftype in ("number", "integer"):
                fields.append({"name": field_name, "type": "float64"})
            elif ftype == "object":
                nested = add_fields(field_schema, f"{type_name}.{field_name}", key_path + [field_name])

                def recurse(value: dict, name=field_name, nested=nested) -> None:
                    if isinstance(value.get(name), dict):
                        value[name] = nested(value[name])

                steps.append(recurse)
                fields.append({"name": field_name, "type": f"{type_name}.{field_name}", "isComplex": True})
            elif ftype == "array":
                items = field_schema.get("items")
                if not isinstance(items, dict):  # itemSchema.type of undefined throws a TypeError
                    raise FoxgloveSchemaError(f"Cannot read properties of undefined (reading 'type'): array {path} "
                                              "has no items schema")
                itype = items.get("type")
                if itype == "boolean":
                    fields.append({"name": field_name, "type": "bool", "isArray": True})
                elif itype == "string":
                    if items.get("contentEncoding") is not None:
                        raise FoxgloveSchemaError(f"Unsupported contentEncoding {_dumps(items['contentEncoding'])} "
                                                  f"for array item {path}")
                    fields.append({"name": field_name, "type": "string", "isArray": True})
                elif itype in ("number", "integer"):
                    fields.append({"name": field_name, "type": "float64", "isArray": True})
                elif itype == "object":
                    nested = add_fields(items, f"{type_name}.{field_name}", key_path + [field_name])

                    def each(value: dict, name=field_name, nested=nested) -> None:
                        if isinstance(value.get(name), list):
                            value[name] = [nested(v) for v in value[name]]

                    steps.append(each)
                    fields.append({"name": field_name, "type": f"{type_name}.{field_name}", "isComplex": True,
                                   "isArray": True})
                else:
                    raise FoxgloveSchemaError(f"Unsupported type {_dumps(itype)} for array item {path}")
            else:  # "null", a list of types, no type (a $ref), anything else
                raise FoxgloveSchemaError(f"Unsupported type {_dumps(ftype)} for {path}")
        datatypes[type_name] = fields

        def postprocess(value: Any) -> Any:
            if isinstance(value, dict):
                for step in steps:
                    step(value)
            return value

        return postprocess

    return datatypes, add_fields(root, root_type_name, [])
