"""The Arduino relay's logic in Python: the twin of ``firmware/arduino_relay/relay_core.cpp``, held to the same
test vectors. Host frames in, ODrive ASCII lines to the boards and frames to the host out; the caller moves the
bytes (the simulator over a pty, the tests directly). Pure logic, no I/O: time is passed in.

Per host frame: SETPOINT writes ``p <motor> <pos> <vel>`` for every slot in its mask, then polls ``f <motor>`` on
one motor per board (round robin between a board's motors; a board whose last poll is still unanswered is not
polled again). When every poll has been answered or has timed out, the answers go back in one FEEDBACK frame.

Torque mode (calibration): TORQUE writes ``c <motor> <torque>`` and marks the slots; SETPOINT then writes them no
``p`` line (ODrive's ``p`` switches back to position control) but still polls them. HOLD ends it: position control
holding where the encoder is (``controller.config.control_mode 3``), then ``p <motor> <pos> 0 0``. IDLE, ARM and
the watchdog end it too, and ARM puts every motor in position control without torque feed-forward before closed
loop, so that a motor idled while it pulled is never armed pulling.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from tether.daemon.transports import relay_protocol as rp

#: How long a board may take to answer ``f``.
REPLY_TIMEOUT_MS = 10
HEARTBEAT_PERIOD_MS = 100
DEFAULT_WATCHDOG_MS = 200
#: Unanswered ``f`` polls a board may have at once.
MAX_PENDING = 4
#: The firmware's buffers (bytes) to the host and to each board: what does not fit is dropped, a frame or a line
#: at a time, and counted (``overflows``).
HOST_BUFFER = 256
BOARD_BUFFER = 256


@dataclass
class _Board:
    line: bytearray = field(default_factory=bytearray)
    pending: list[tuple[int, int]] = field(default_factory=list)  # (slot, deadline_ms), oldest first
    last_polled: int = -1


class RelayCore:
    def __init__(self, boards: int = rp.BOARDS) -> None:
        self.boards = [_Board() for _ in range(boards)]
        self.parser = rp.FrameParser()
        self.host_seq = rp.SeqTracker()
        self.seq = 0
        self.watchdog_ms = DEFAULT_WATCHDOG_MS
        self.last_host_ms: int | None = None
        self.tripped = False
        self.armed = 0
        self.torque = 0  # slots in torque mode, as far as the relay asked
        self.next_heartbeat_ms: int | None = None
        self.muted: set[int] = set()  # fault injection: frame types this relay no longer sends
        self.feedback: dict[int, tuple[float, float]] = {}
        self.to_host = bytearray()
        self.to_board = [bytearray() for _ in range(boards)]
        self.overflows = 0

    # ----- output ---------------------------------------------------------------------------------------------

    def _send(self, ftype: int, payload: bytes = b"") -> None:
        if ftype in self.muted:
            return
        if len(self.to_host) + rp.OVERHEAD + len(payload) > HOST_BUFFER:
            self.overflows += 1
            return
        self.to_host += rp.encode_frame(self.seq, ftype, payload)
        self.seq = (self.seq + 1) & 0xFF

    def _to_board(self, board: int, line: bytes) -> None:
        if len(self.to_board[board]) + len(line) > BOARD_BUFFER:
            self.overflows += 1
            return
        self.to_board[board] += line

    def _error(self, code: rp.ErrorCode, board: int = rp.NO_BOARD, motor: int = 0) -> None:
        self._send(rp.FrameType.ERROR, rp.RelayError(code, board, motor).encode())

    def drain_boards(self) -> dict[int, bytes]:
        """What to write to each board's UART now (boards with nothing to send left out)."""
        out = {b: bytes(buf) for b, buf in enumerate(self.to_board) if buf}
        for buf in self.to_board:
            buf.clear()
        return out

    def drain_host(self) -> bytes:
        out = bytes(self.to_host)
        self.to_host.clear()
        return out

    # ----- host side ------------------------------------------------------------------------------------------

    def from_host(self, data: bytes, now_ms: int) -> dict[int, bytes]:
        """Feed bytes from the host; returns what each board must be sent."""
        for frame in self.parser.feed(data):
            self.last_host_ms = now_ms
            self.host_seq.see(frame.seq)
            try:
                self._handle(frame, now_ms)
            except rp.ProtocolError:
                self._error(rp.ErrorCode.BAD_FRAME)
        return self.drain_boards()

    def _wired(self, slots: list[int]) -> list[int]:
        ok = [s for s in slots if s // rp.MOTORS_PER_BOARD < len(self.boards)]
        for slot in slots:
            if slot not in ok:
                self._error(rp.ErrorCode.NOT_WIRED, slot // rp.MOTORS_PER_BOARD, slot % rp.MOTORS_PER_BOARD)
        return ok

    def _handle(self, frame: rp.Frame, now_ms: int) -> None:
        kind = frame.type
        if kind == rp.FrameType.SETPOINT:
            slots, pairs = rp.decode_pairs(frame.payload)
            wired = self._wired(slots)
            for slot, (pos, vel) in zip(slots, pairs, strict=True):
                if slot in wired and not self.torque >> slot & 1:
                    self._to_board(slot // 2, rp.setpoint_line(slot % 2, pos, vel))
            self._poll_round_robin(wired, now_ms)
        elif kind == rp.FrameType.POLL:
            for slot in self._wired(rp.mask_slots(rp.decode_mask(frame.payload))):
                self._poll(slot, now_ms)
        elif kind in (rp.FrameType.ARM, rp.FrameType.IDLE):
            slots = self._wired(rp.mask_slots(rp.decode_mask(frame.payload)))
            arm = kind == rp.FrameType.ARM
            if arm:
                for board in sorted({s // 2 for s in slots}):
                    self._to_board(board, rp.CLEAR_ERRORS_LINE)
                self.tripped = False
            for slot in slots:
                if arm:  # a motor idled while it pulled is never armed pulling
                    self._to_board(slot // 2, rp.zero_torque_line(slot % 2))
                    self._to_board(slot // 2, rp.control_mode_line(slot % 2, rp.CONTROL_POSITION))
                self._to_board(slot // 2, rp.state_line(slot % 2, rp.AXIS_CLOSED_LOOP if arm else rp.AXIS_IDLE))
            mask = rp.slot_mask(slots)
            self.armed = self.armed | mask if arm else self.armed & ~mask
            self.torque &= ~mask
            self._send(rp.FrameType.ACK, rp.encode_ack(frame.seq, kind))
        elif kind in (rp.FrameType.TORQUE, rp.FrameType.HOLD):
            slots, values = rp.decode_values(frame.payload)
            pull = kind == rp.FrameType.TORQUE
            # Every value printed before any line is queued: a frame is refused whole, never half done.
            lines = [[rp.torque_line(s % 2, v)] if pull else [rp.control_mode_line(s % 2, rp.CONTROL_POSITION),
                                                              rp.hold_line(s % 2, v)]
                     for s, v in zip(slots, values, strict=True)]
            wired = self._wired(slots)
            for slot, texts in zip(slots, lines, strict=True):
                if slot in wired:
                    for text in texts:
                        self._to_board(slot // 2, text)
            mask = rp.slot_mask(wired)
            self.torque = self.torque | mask if pull else self.torque & ~mask
            self._send(rp.FrameType.ACK, rp.encode_ack(frame.seq, kind))
        elif kind == rp.FrameType.CONFIG:
            if len(frame.payload) != 2:
                raise rp.ProtocolError("CONFIG carries a 2-byte watchdog")
            self.watchdog_ms = max(1, int.from_bytes(frame.payload, "little"))
            self._send(rp.FrameType.ACK, rp.encode_ack(frame.seq, kind))
        elif kind == rp.FrameType.HEARTBEAT:
            if frame.payload:
                raise rp.ProtocolError("a host heartbeat is empty")
        else:
            raise rp.ProtocolError(f"unknown frame type 0x{kind:02x}")

    def _poll_round_robin(self, slots: list[int], now_ms: int) -> None:
        for index, board in enumerate(self.boards):
            if board.pending:
                continue
            mine = [s for s in slots if s // 2 == index]
            if mine:
                later = [s for s in mine if s > board.last_polled]
                self._poll(later[0] if later else mine[0], now_ms)

    def _poll(self, slot: int, now_ms: int) -> None:
        board = self.boards[slot // 2]
        if len(board.pending) >= MAX_PENDING:
            return
        board.pending.append((slot, now_ms + REPLY_TIMEOUT_MS))
        board.last_polled = slot
        self._to_board(slot // 2, rp.poll_line(slot % 2))

    # ----- board side -----------------------------------------------------------------------------------------

    def from_board(self, index: int, data: bytes) -> None:
        board = self.boards[index]
        *lines, rest = (bytes(board.line) + data).split(b"\n")
        board.line = bytearray(rest[:rp.MAX_LINE_CHARS])  # a line's bytes past the limit are dropped
        for whole in lines:
            line = whole[:rp.MAX_LINE_CHARS]
            if not board.pending:
                continue  # nothing asked: an unsolicited line (a board's reply to `w` is silent)
            slot, _ = board.pending.pop(0)
            try:
                self.feedback[slot] = rp.parse_feedback_line(line)
            except rp.ProtocolError:
                self._error(rp.ErrorCode.BOARD_REPLY, index, slot % 2)
            self._flush_feedback()

    def _flush_feedback(self) -> None:
        if any(board.pending for board in self.boards) or not self.feedback:
            return
        slots = sorted(self.feedback)
        self._send(rp.FrameType.FEEDBACK, rp.encode_pairs(rp.slot_mask(slots), [self.feedback[s] for s in slots]))
        self.feedback.clear()

    # ----- time -----------------------------------------------------------------------------------------------

    def poll(self, now_ms: int) -> dict[int, bytes]:
        """Timeouts, the host-silence watchdog and the heartbeat; returns what each board must be sent."""
        for index, board in enumerate(self.boards):
            while board.pending and board.pending[0][1] <= now_ms:
                slot, _ = board.pending.pop(0)
                self._error(rp.ErrorCode.BOARD_TIMEOUT, index, slot % 2)
                self._flush_feedback()
        silent = self.last_host_ms is not None and now_ms - self.last_host_ms > self.watchdog_ms
        if silent and not self.tripped:
            self.trip()
        if self.next_heartbeat_ms is None or now_ms >= self.next_heartbeat_ms:
            self.next_heartbeat_ms = now_ms + HEARTBEAT_PERIOD_MS
            flags = (rp.ARMED if self.armed else 0) | (rp.WATCHDOG_TRIPPED if self.tripped else 0)
            self._send(rp.FrameType.HEARTBEAT,
                       rp.RelayHeartbeat(flags, self.parser.crc_errors, self.host_seq.gaps).encode())
        return self.drain_boards()

    def trip(self) -> None:
        """The host went silent: every motor of every board idle, and say so."""
        for index in range(len(self.boards)):
            for motor in range(rp.MOTORS_PER_BOARD):
                self._to_board(index, rp.state_line(motor, rp.AXIS_IDLE))
        self.armed = 0
        self.torque = 0
        self.tripped = True
        self._error(rp.ErrorCode.WATCHDOG)
