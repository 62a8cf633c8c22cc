"""Text for one-line messages: a value quoted in an error, cut to a length; JSON that neither reads nor writes NaN and
Infinity.

The bottom layer (imports nothing of the project): plant_sim and every ninode_ros layer quote values through it, so
a quoted value is cut the same way everywhere.
"""
from __future__ import annotations

import json
import math

CLIP_CHARS = 200                       # longest value quoted in a message, unless the caller says otherwise


def clip(value, limit: int = CLIP_CHARS, *, one_line: bool = False) -> str:
    """`value` as text (a str as is, anything else as its repr) cut to `limit` characters, saying how long it was:
    'abc... (1234 characters)'. one_line: every run of whitespace (newlines included) becomes one space first.
    Quote a str with repr(value) (or `!r` around the result) when its quotes matter."""
    text = value if isinstance(value, str) else repr(value)
    if one_line:
        text = ' '.join(text.split())
    if len(text) <= limit:
        return text
    return f'{text[:limit]}... ({len(text)} characters)'


def refuse_constant(name):
    """json.loads' parse_constant hook: NaN, Infinity and -Infinity are refused (ValueError), not read as floats."""
    raise ValueError(f'{name} is not a number')


def finite_json(value, indent: int | None = 1) -> str:
    """`value` as strict JSON text that every JSON parser reads: each float that is not finite (a diverged loop's J,
    the NaN of a statistic over no members) is written as null, where json.dumps would write the NaN / Infinity that
    strict parsers (and refuse_constant) refuse. Dicts, lists and tuples are walked; anything else json.dumps
    refuses still raises."""
    def finite(v):
        if isinstance(v, float):
            return v if math.isfinite(v) else None
        if isinstance(v, dict):
            return {k: finite(item) for k, item in v.items()}
        if isinstance(v, (list, tuple)):
            return [finite(item) for item in v]
        return v
    return json.dumps(finite(value), indent=indent, allow_nan=False)
