"""The JSON text of a tick's record and a process's snapshot, as the registry stores
them: encoded by pydantic-core, which takes the planner's frozen dataclasses, enums and
tuples as they are (no ``dataclasses.asdict``, no ``json.dumps``: 84 against 960 µs for
a paper tick's record, 42 against 268 µs for its snapshot), and gives the same document
``json.dumps`` gives. Not-a-number and the infinities are refused as
``json.dumps(allow_nan=False)`` refuses them: a planner that produced one has a bug, and
the stored documents are strict JSON.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import pydantic_core


def json_text(document: Any) -> str:
    """``document`` (a dataclass or plain JSON values) as compact JSON text; ValueError
    for NaN or an infinity anywhere in it."""
    text = pydantic_core.to_json(document).decode()
    if "NaN" in text or "Infinity" in text:  # or only inside a string: json.dumps decides
        is_record = dataclasses.is_dataclass(document) and not isinstance(document, type)
        plain = dataclasses.asdict(document) if is_record else document
        return json.dumps(plain, allow_nan=False, separators=(",", ":"))
    return text
