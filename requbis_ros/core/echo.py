"""Bounded echo of outside input in messages (no ROS).

A refusal names what it refused, but input comes from anybody on the network: a 1 MB
joint name, or a list of 30 000 of them, must not come back whole in an answer or a log
line. :func:`show` is ``repr`` cut to ``limit`` characters with the length said;
:func:`show_list` the first few items of a sequence and how many there were;
:func:`clip` a text (a peer's message) cut the same way, without quotes.
"""

from __future__ import annotations

from typing import Sequence

LIMIT = 64  # characters of one value shown
ITEMS = 4  # items of a sequence shown


def show(value, limit: int = LIMIT) -> str:
    """``repr(value)``, or its first ``limit`` characters, an ellipsis and the length (for
    a string, its length in characters; else of the repr)."""
    if isinstance(value, str) and len(value) > limit:
        return f"{value[:limit]!r}... ({len(value)} characters)"
    if isinstance(value, (bytes, bytearray)) and len(value) > limit:
        return f"{bytes(value[:limit])!r}... ({len(value)} bytes)"
    text = repr(value)
    if len(text) > limit:
        return f"{text[:limit]}... ({len(text)} characters)"
    return text


def clip(text: str, limit: int = 4 * LIMIT) -> str:
    """``text`` itself (no quotes), cut to ``limit`` characters with the length said."""
    text = str(text)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def show_list(items: Sequence, n: int = ITEMS, limit: int = LIMIT) -> str:
    """The first ``n`` items (each through :func:`show`) in brackets, and how many more."""
    shown = ", ".join(show(x, limit) for x in items[:n])
    more = len(items) - n
    return f"[{shown}, ... {more} more]" if more > 0 else f"[{shown}]"
