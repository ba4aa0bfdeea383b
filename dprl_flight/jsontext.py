"""JSON from files and messages the project did not write itself, parsed without ever raising anything but
json.JSONDecodeError: a document nested deeper than Python's recursion limit (a hostile or broken file) is a
decode error like any other, so every loader's existing "not valid JSON" message and exit code cover it."""

from __future__ import annotations

import json
from typing import Any


def loads(text: str | bytes) -> Any:
    """json.loads, with excessive nesting reported as json.JSONDecodeError (position 0) instead of RecursionError."""
    try:
        return json.loads(text)
    except RecursionError:
        doc = text if isinstance(text, str) else ""
        raise json.JSONDecodeError("nested too deeply (more levels than Python's recursion limit)", doc, 0) from None
