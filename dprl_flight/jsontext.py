"""JSON from files and messages the project did not write itself, parsed without ever raising anything but
json.JSONDecodeError, so that every loader's existing "not valid JSON" message and exit code cover a hostile or
broken document too: one nested deeper than Python's recursion limit (json raises RecursionError), an integer of
more digits than int() converts (sys.get_int_max_str_digits(), 4300: json raises a plain ValueError), bytes that are
not UTF-8 (UnicodeDecodeError, a ValueError too)."""

from __future__ import annotations

import json
import sys
from typing import Any


def loads(text: str | bytes) -> Any:
    """json.loads, with excessive nesting, an over-long integer and undecodable bytes reported as
    json.JSONDecodeError (position 0 where json gives none) instead of RecursionError, ValueError or
    UnicodeDecodeError. Valid input parses exactly as json.loads parses it."""
    doc = text if isinstance(text, str) else ""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        raise
    except RecursionError:
        raise json.JSONDecodeError("nested too deeply (more levels than Python's recursion limit)", doc, 0) from None
    except UnicodeDecodeError as exc:
        raise json.JSONDecodeError(f"not UTF-8 (or UTF-16/32) text: {exc.reason} at byte {exc.start}", doc,
                                   0) from None
    except ValueError as exc:
        if "integer string conversion" not in str(exc):  # nothing else is known to get here; say it as json would
            raise json.JSONDecodeError(" ".join(str(exc).split()), doc, 0) from None
        raise json.JSONDecodeError(f"an integer of more than {sys.get_int_max_str_digits()} digits", doc,
                                   0) from None
