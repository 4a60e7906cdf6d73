"""The fuzzing client: hypothesis batches of frames, sent as one byte stream cut at random, every reply checked.

It connects as user nobody when the tests run as root, so control methods are fuzzed too and must be refused;
as the daemon's own user otherwise, when they are left out so that the job keeps running.
"""

from __future__ import annotations

import itertools
import json
import random
import socket
import time
from collections import Counter
from typing import Any

from hypothesis import HealthCheck, Phase, given, seed, settings

from tests.fuzz.frames import DERIVED_PER_FRAME, Frame, Seed, batches, classify, derive
from tests.peer_util import connect_as
from tether.protocol.errors import ErrorCode

CODES = {int(code) for code in ErrorCode}
#: How long the sender waits for a reply (with nothing arriving) before the frames unanswered are called lost.
REPLY_TIMEOUT_S = 30.0


class Sender:
    def __init__(self, path: str, uid: int, gid: int) -> None:
        self.path, self.uid, self.gid = path, uid, gid
        self.ids = itertools.count(1)
        self.codes: Counter[str] = Counter()
        self.frames = 0
        self.sock, self.reader = self._connect()

    def _connect(self) -> tuple[socket.socket, Any]:
        sock = connect_as(self.path, self.uid, self.gid, REPLY_TIMEOUT_S)
        return sock, sock.makefile("rb")

    def reconnect_mid_frame(self) -> None:
        """Leave with half a frame sent, as a client that crashes does; carry on on a new connection."""
        self.sock.sendall(b'{"jsonrpc":"2.0","id":0,"method":"sta')
        self.reader.close()
        self.sock.close()
        self.sock, self.reader = self._connect()

    def batch(self, seeds: list[Seed], rng_seed: int, cuts: list[int]) -> None:
        raw = [seed if isinstance(seed, bytes) else json.dumps(seed).encode() for seed in seeds]
        raw += derive(random.Random(rng_seed), raw, DERIVED_PER_FRAME * len(raw))
        frames = [frame for data in raw if (frame := classify(data, self.ids)) is not None]
        stream = b"".join(frame.data + b"\n" for frame in frames)
        position = 0
        for cut in itertools.cycle(cuts):
            if position >= len(stream):
                break
            self.sock.sendall(stream[position:position + cut])
            position += cut
        self._replies(frames)
        self.frames += len(frames)

    def _replies(self, frames: list[Frame]) -> None:
        expected = {reply for frame in frames for reply in frame.replies if reply is not None}
        null_replies = sum(reply is None for frame in frames for reply in frame.replies)
        while expected or null_replies:
            try:
                line = self.reader.readline()  # each read waits at most REPLY_TIMEOUT_S
            except TimeoutError:
                line = b""
            if not line:
                raise AssertionError(f"no reply for {len(expected)} request(s) and {null_replies} bad frame(s) of "
                                     f"this batch: {[frame.data[:200] for frame in frames][:10]}")
            message = json.loads(line)
            if isinstance(message, dict) and message.get("method") == "notify":
                continue
            for reply in message if isinstance(message, list) else [message]:  # a batch: one array of replies
                null_replies = self._reply(reply, expected, null_replies, frames)

    def _reply(self, reply: dict[str, Any], expected: set[int | str], null_replies: int, frames: list[Frame]) -> int:
        """Check one reply against what the batch expects; returns the null-id replies still due."""
        assert reply.get("jsonrpc") == "2.0" and ("result" in reply) != ("error" in reply), reply
        if "error" in reply:
            code = reply["error"]["code"]
            assert code in CODES and code != ErrorCode.INTERNAL_ERROR, reply
            self.codes[ErrorCode(code).name.lower()] += 1
        else:
            self.codes["ok"] += 1
        request_id = reply.get("id")
        if request_id is None:
            null_replies -= 1
            assert null_replies >= 0, (f"more null-id replies than bad frames: {reply}; frames expecting an id: "
                                       f"{[f.data[:300] for f in frames if set(f.replies) & expected]}")
        else:
            assert request_id in expected, f"a reply to no request of this batch, or a second one: {reply}"
            expected.discard(request_id)
        return null_replies

    def close(self) -> None:
        self.reader.close()
        self.sock.close()


def fuzz(path: str, frames: int, *, uid: int, gid: int, control: bool, batch_size: int = 10, seed_value: int = 0
         ) -> dict[str, Any]:
    """Send ``frames`` frames (rounded up to whole batches) as peer uid/gid; ``control``: fuzz the control
    methods too. Returns counts of replies by kind."""
    sender = Sender(path, uid, gid)
    # A few derived frames are blank lines, which the server skips by design: draw a few batches more than the
    # count needs, and stop sending once it is reached.
    examples = max(1, -(-frames // (batch_size * (1 + DERIVED_PER_FRAME)))) * 21 // 20 + 1
    batch_number = itertools.count()
    started = time.monotonic()

    @seed(seed_value)
    @settings(max_examples=examples, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(batches(control, batch_size))
    def one(example: tuple[list[Seed], int, list[int]]) -> None:
        if sender.frames >= frames:
            return
        sender.batch(*example)
        if next(batch_number) % 10 == 9:
            sender.reconnect_mid_frame()

    try:
        one()
    finally:
        sender.close()
    return {"frames": sender.frames, "seconds": time.monotonic() - started, "replies": dict(sender.codes)}
