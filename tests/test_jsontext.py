"""jsontext.loads: JSON the project did not write raises json.JSONDecodeError and nothing else, so every loader's
one "not valid JSON" line covers it: nesting past the recursion limit, an integer past Python's 4300-digit limit
for int() (json raised a plain ValueError, which loaders catching JSONDecodeError let through), bytes that are not
UTF-8; valid input parses exactly as json.loads parses it."""

from __future__ import annotations

import json
import sys

import pytest

from dprl_flight import jsontext


@pytest.mark.parametrize("text, words", [
    ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    (b'{"a": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "nested too deeply"),
    ("1" * 5000, "an integer of more than 4300 digits"),
    ('{"seed": -' + "9" * 4301 + "}", "an integer of more than 4300 digits"),
    (b'[' + b"7" * 10_000 + b']', "an integer of more than 4300 digits"),
    (b'{"a": "\xff"}', "not UTF-8"),
])
def test_hostile_json_is_a_decode_error_and_nothing_else(text, words):
    with pytest.raises(json.JSONDecodeError) as exc:
        jsontext.loads(text)
    assert type(exc.value) is json.JSONDecodeError and words in str(exc.value), exc.value
    assert exc.value.__cause__ is None and exc.value.__suppress_context__  # one line, no chained traceback


@pytest.mark.parametrize("text", [
    '{"a": [1, 2.5, -3e-7, true, null], "b": {"c": "\\u00e9"}}',
    b'{"bytes": [1, 2]}',
    "9" * sys.get_int_max_str_digits(),  # at the limit: still an integer
    "[" * 500 + "]" * 500,  # nested, but well within the recursion limit
    "1e999",  # json's own reading: inf (the loaders check finiteness themselves)
])
def test_valid_json_is_unchanged(text):
    assert jsontext.loads(text) == json.loads(text)


def test_malformed_json_is_still_jsons_own_error():
    with pytest.raises(json.JSONDecodeError, match="Expecting value") as exc:
        jsontext.loads('{"a": }')
    assert exc.value.pos == 6
