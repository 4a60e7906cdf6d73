"""What the fuzzer sends, and the reply each frame must get.

Hypothesis draws the seeds of each batch: requests (a method, real or not, with params shaped after its model or
not at all), bad envelopes (JSON that is no request object) and oversize lines. Random byte streams are then
derived from them quickly (hypothesis alone draws a few hundred frames a second): bytes flipped, inserted,
deleted, cut short, spliced from two frames, random bytes outright, or repeated, from a random generator that hypothesis
seeds, so every batch is reproducible.

Each frame is classified the way the server will see it: a JSON object with a usable id (a string, a finite
number, null) gets exactly one reply carrying that id (the sender makes ids unique); a batch (an array) gets one
array with a reply per element (an empty one, a single error); anything else that is not blank gets one error
reply with id null. A derived object that would be a notification (no id: no reply, whatever becomes of it) is
numbered instead, in a batch too, so that no frame may go unanswered unnoticed.
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from hypothesis import strategies as st

from tether.protocol.messages import METHODS

#: The fuzzing daemon's frame limit (server.max_frame_bytes): small, so that oversize frames are cheap.
MAX_FRAME_BYTES = 4096
#: Random byte frames derived per hypothesis frame.
DERIVED_PER_FRAME = 9

scalars = (st.none() | st.booleans() | st.integers(-(2**70), 2**70)
           | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=20))
json_values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=10), inner, max_size=4), max_leaves=10)


def method_names(control: bool) -> list[str]:
    """Real methods (control ones only when the fuzzing peer is refused them). ``subscribe`` is left out: a
    thousand live subscriptions would fuzz the machine's CPU, not the protocol."""
    return sorted(name for name, spec in METHODS.items()
                  if name != "subscribe" and (control or spec.access == "read"))


def _params(method: str) -> st.SearchStrategy[Any]:
    fields = sorted(METHODS[method].params.model_fields) if method in METHODS else []
    keys = st.sampled_from(fields) | st.text(max_size=8) if fields else st.text(max_size=8)
    return st.just({}) | st.dictionaries(keys, json_values, max_size=3) | json_values


def requests(control: bool) -> st.SearchStrategy[dict[str, Any]]:
    """A request without its id (the sender numbers it): mostly a well-formed envelope for a real method with
    its own parameter names holding random values (so the methods are reached), else anything goes."""
    real = st.sampled_from(method_names(control))
    well_formed = real.flatmap(lambda name: st.fixed_dictionaries(
        {"jsonrpc": st.just("2.0"), "method": st.just(name), "params": _params(name)}))
    anything = (real | st.text(max_size=16)).flatmap(lambda name: st.fixed_dictionaries(
        {"method": st.just(name)}, optional={"jsonrpc": st.just("2.0") | json_values, "params": _params(name),
                                             "unexpected": json_values}))
    return st.one_of(well_formed, well_formed, anything)


def _not_a_request_object(value: Any) -> bool:
    return not isinstance(value, dict) or not _has_id(value)


def _has_id(message: dict[str, Any]) -> bool:
    request_id = message.get("id")
    if isinstance(request_id, float):
        return math.isfinite(request_id)
    return isinstance(request_id, str | int | type(None)) and not isinstance(request_id, bool) and "id" in message


bad_envelopes = json_values.filter(_not_a_request_object).map(lambda v: json.dumps(v).encode())
oversize = st.integers(MAX_FRAME_BYTES + 1, 3 * MAX_FRAME_BYTES).map(
    lambda n: b'{"jsonrpc":"2.0","method":"ping","params":{"x":"' + b"a" * n + b'"}}')

#: One hypothesis frame: a request to number (a dict), a batch of them (a list) or finished bytes.
Seed = dict[str, Any] | list[Any] | bytes


def seeds(control: bool) -> st.SearchStrategy[Seed]:
    return st.one_of(requests(control), requests(control), bad_envelopes, oversize,
                     st.lists(requests(control) | json_values, max_size=4))


def batches(control: bool, size: int) -> st.SearchStrategy[tuple[list[Seed], int, list[int]]]:
    """``size`` seed frames, the random generator's seed for the frames derived from them, and the chunk sizes
    to cut the batch's byte stream into."""
    return st.tuples(st.lists(seeds(control), min_size=size, max_size=size), st.integers(0, 2**32 - 1),
                     st.lists(st.integers(1, 4096), min_size=1, max_size=16))


@dataclass(frozen=True)
class Frame:
    data: bytes  # one line, without its newline
    replies: tuple[int | str | None, ...]  # the ids its reply carries: one, or one per element of a batch


def classify(data: bytes, ids: Iterator[int]) -> Frame | None:
    """The frame as the server will see it, renumbered where it would carry an id (or be a notification); None
    when the server would skip it (a blank line)."""
    data = data.replace(b"\n", b"")
    if len(data) > MAX_FRAME_BYTES:  # measured before the server drops a trailing \r, as it does
        return Frame(data, (None,))
    data = data.rstrip(b"\r")
    if not data.strip():
        return None
    try:
        message = json.loads(data.decode("utf-8"), parse_constant=_not_json)  # NaN and Infinity are not JSON
    except (ValueError, RecursionError):  # not UTF-8, or not JSON (a BOM or a NUL is not JSON text either)
        return Frame(data, (None,))
    if isinstance(message, dict) and (_has_id(message) or "id" not in message):
        return _renumbered({**message, "id": (reply := next(ids))}, (reply,))
    if isinstance(message, list) and message:
        elements, replies = [], []
        for element in message:
            if isinstance(element, dict) and (_has_id(element) or "id" not in element):
                element = {**element, "id": next(ids)}
            elements.append(element)
            replies.append(element["id"] if isinstance(element, dict) and _has_id(element) else None)
        return _renumbered(elements, tuple(replies))
    return Frame(data, (None,))


def _renumbered(message: Any, replies: tuple[int | str | None, ...]) -> Frame:
    try:
        data = json.dumps(message, allow_nan=False).encode()
    except ValueError:  # a number that overflowed to an infinity: sent as one, a parse error
        return Frame(json.dumps(message).encode(), (None,))
    return Frame(data, replies) if len(data) <= MAX_FRAME_BYTES else Frame(data, (None,))


def _not_json(name: str) -> None:
    raise ValueError(name)


def derive(rng: random.Random, frames: list[bytes], count: int) -> list[bytes]:
    """``count`` byte frames mutated from ``frames``, random outright, or repeated as they are."""
    out = []
    for _ in range(count):
        base = bytearray(rng.choice(frames))
        kind = rng.randrange(8)
        if kind >= 6:  # as it is: a well-formed request reaches its method again, under a new id
            pass
        elif kind == 0 and base:  # flip bytes
            for _ in range(rng.randint(1, 4)):
                base[rng.randrange(len(base))] = rng.randrange(256)
        elif kind == 1:  # insert bytes
            at = rng.randint(0, len(base))
            base[at:at] = rng.randbytes(rng.randint(1, 8))
        elif kind == 2 and base:  # delete a run
            at = rng.randrange(len(base))
            del base[at:at + rng.randint(1, 8)]
        elif kind == 3:  # cut short
            base = base[:rng.randint(0, len(base))]
        elif kind == 4:  # splice two frames
            other = rng.choice(frames)
            base = base[:rng.randint(0, len(base))] + other[rng.randint(0, len(other)):]
        else:  # random bytes
            base = bytearray(rng.randbytes(rng.randint(1, 200)))
        out.append(bytes(base))
    return out
