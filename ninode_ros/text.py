"""Text for one-line messages: a value quoted in an error, cut to a length; JSON that refuses NaN and Infinity.

The bottom layer (imports nothing of the project): plant_sim and every ninode_ros layer quote values through it, so
a quoted value is cut the same way everywhere.
"""
from __future__ import annotations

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
