"""The Arduino relay and its ODrive boards, simulated on a pty: ``tetherd`` opens the pty's path as if it were
the MEGA's USB serial port and speaks the real binary framing; the relay logic (``RelayCore``, the firmware's
twin) forwards ODrive ASCII to simulated boards (``ODriveAsciiBoard``) that follow their setpoints.

The path handed out is a symlink to the pty, so that a test can make the device vanish (the pty closes, as when
the USB cable is pulled) and come back under the same name. Fault injection: heartbeats that stop, garbled
bytes on either wire and dropped frames on the relay -> host wire.

With a true cable machine (``options.truth``, ``cable_truth.TorqueWinches``), a motor in closed loop and torque
control reels its cable tight at the tension its torque makes, as the ODrive CAN simulator's do, and its ``f``
replies read the cable's length there.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import random
import shutil
import tempfile
import termios
import time
import tty
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tether.daemon.sim.cable_truth import TorqueWinches
from tether.daemon.sim.odrive_ascii import ODriveAsciiBoard
from tether.daemon.sim.relay import RelayCore
from tether.daemon.transports import cansimple as cs
from tether.daemon.transports import relay_protocol as rp
from tether.daemon.transports.arduino_uart import ArduinoUartOptions, relay_slots
from tether.daemon.transports.base import AxisBinding, Simulator
from tether.daemon.transports.units import TurnsMap

#: How often the relay's clock runs when no byte arrives (timeouts, watchdog, heartbeats).
POLL_PERIOD_S = 0.002
#: What the sketch reads from the host a pass of its loop, before it hands the boards their lines.
HOST_READ_BYTES = 64


class RelaySimulator(Simulator):
    FAULTS = {
        "vanish": "the USB cable is pulled: the port goes, the relay resets and the boards idle",
        "heartbeat_stop": "the relay stops sending its heartbeats",
        "drop": "a share `value` (default 0.1) of the relay's frames to the host is lost",
        "garble": "a share `value` (default 1) of the relay's frames to the host has a byte flipped",
        "clear": "end the injected faults (a vanished port comes back; the relay starts again from reset)",
    }

    def inject(self, fault: str, address: int | str | None = None, value: float | None = None) -> str:
        if fault not in self.FAULTS:
            raise ValueError(f"no fault {fault!r} (faults: {', '.join(self.FAULTS)})")
        if address is not None:
            raise ValueError("the relay's faults are on its one link: give no address")
        share = 0.1 if value is None and fault == "drop" else 1.0 if value is None else value
        if fault in ("drop", "garble") and not 0.0 < share <= 1.0:
            raise ValueError(f"{fault}: the share must be within (0, 1], not {share}")
        if fault == "vanish":
            self.vanish()
        elif fault == "heartbeat_stop":
            self.mute(rp.FrameType.HEARTBEAT)
        elif fault == "drop":
            self.drop_fraction = share
        elif fault == "garble":
            self.garble_fraction = share
        else:
            self.drop_fraction = self.garble_fraction = 0.0
            self.mute(rp.FrameType.HEARTBEAT, muted=False)
            if self.master is None:
                self.reappear()
        return f"relay: {self.FAULTS[fault]}" + (f" ({share:g})" if fault in ("drop", "garble") else "")

    def __init__(self, options: ArduinoUartOptions, axes: Sequence[AxisBinding], *, time_constant_s: float = 0.005,
                 speed_margin: float = 1.5, seed: int = 0, winches: TorqueWinches | None = None) -> None:
        self.options = options
        boards = len(options.board_baud)
        slots = relay_slots("relay simulator", axes, boards)
        self.slots = slots
        self.winches = winches
        turns = TurnsMap(axes)
        home, _ = turns.to_turns(np.array([a.settings.limits().home for a in axes]), np.zeros(len(axes)))
        speed = np.array([a.settings.limits().max_speed * a.settings.turns_per_unit() for a in axes]) * speed_margin
        position = np.zeros(2 * boards)
        max_speed = np.ones(2 * boards)
        position[slots], max_speed[slots] = home, speed
        self.boards = [ODriveAsciiBoard(list(position[2 * b:2 * b + 2]), list(max_speed[2 * b:2 * b + 2]),
                                        time_constant_s) for b in range(boards)]
        self.motor_of = [(self.boards[s // rp.MOTORS_PER_BOARD], s % rp.MOTORS_PER_BOARD) for s in slots]
        self.core = RelayCore(boards)
        self.folder = Path(tempfile.mkdtemp(prefix="tether-relay-"))
        self.path = self.folder / "ttyRELAY"
        self.master: int | None = None
        self.slave: int | None = None
        self.task: asyncio.Task[None] | None = None
        self.random = random.Random(seed)
        self.drop_fraction = 0.0    # share of relay -> host frames lost
        self.garble_fraction = 0.0  # share of relay -> host frames with one byte flipped
        self.garble_host_fraction = 0.0  # share of reads from the host with one byte flipped
        self.frames_sent = 0
        self.frames_dropped = 0
        self.frames_garbled = 0
        self.pending = bytearray()  # relay -> host bytes the pty has not taken yet
        self.deaf_until = 0.0  # fault injection: until this monotonic time the relay hears nothing (booting)

    # ----- lifecycle ------------------------------------------------------------------------------------------

    async def start(self) -> ArduinoUartOptions:
        self._open_pty()
        self.task = asyncio.get_running_loop().create_task(self._clock(), name="relay-sim-clock")
        return self.options.model_copy(update={"port": str(self.path)})

    async def stop(self) -> None:
        if self.task is not None:
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.task
            self.task = None
        self._close_pty()
        shutil.rmtree(self.folder, ignore_errors=True)

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave, termios.TCSANOW)
        os.set_blocking(master, False)
        # The simulator holds the slave open itself, so the master never sees a hang-up while tetherd reopens it.
        self.master, self.slave = master, slave
        tmp = self.path.with_suffix(".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.path)
        asyncio.get_running_loop().add_reader(master, self._readable)

    def _close_pty(self) -> None:
        if self.master is not None:
            loop = asyncio.get_running_loop()
            loop.remove_reader(self.master)
            loop.remove_writer(self.master)
            os.close(self.master)
        self.pending.clear()
        if self.slave is not None:
            os.close(self.slave)
        self.master = self.slave = None
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    # ----- fault injection ------------------------------------------------------------------------------------

    def vanish(self) -> None:
        """The USB cable is pulled: the device node goes, the relay resets, the boards' watchdogs idle them."""
        self._close_pty()
        for board in self.boards:
            board.idle_all()
        self.core = RelayCore(len(self.boards))

    def reappear(self) -> None:
        self._open_pty()

    def mute(self, ftype: rp.FrameType, muted: bool = True) -> None:
        """The relay stops (or resumes) sending one kind of frame, e.g. its heartbeats."""
        if muted:
            self.core.muted.add(ftype)
        else:
            self.core.muted.discard(ftype)

    # ----- the wire -------------------------------------------------------------------------------------------

    def _readable(self) -> None:
        assert self.master is not None
        try:
            data = os.read(self.master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # the slave side hung up: nothing to read until someone opens it again
            return
        now = time.monotonic()
        if now < self.deaf_until:
            return
        if self.garble_host_fraction and self.random.random() < self.garble_host_fraction:
            garbled = bytearray(data)
            garbled[self.random.randrange(len(garbled))] ^= 1 << self.random.randrange(8)
            data = bytes(garbled)
        for start in range(0, len(data), HOST_READ_BYTES):  # the relay's buffers hold what one pass reads
            self._to_boards(self.core.from_host(data[start:start + HOST_READ_BYTES], _ms(now)), now)
        self._flush()

    def _to_boards(self, lines: dict[int, bytes], now: float) -> None:
        self._advance(now)
        for index, data in lines.items():
            reply = self.boards[index].receive(data, now)
            if reply:
                self.core.from_board(index, reply)

    def _advance(self, now: float) -> None:
        """With a true machine: every board's motors up to ``now``, then the winches in torque control pull on it.
        Without one nothing is needed here (a board runs its motors up to now as it receives its lines): this runs
        every pass of the clock, 500 times a second, and stepping every board in it doubled an idle simulator's
        CPU."""
        if self.winches is None:
            return
        for board in self.boards:
            board.advance(now)
        pulling = np.array([bool(board.pulling()[m]) for board, m in self.motor_of])
        moved = self.winches.pull(self._positions(), np.array([board.torque_nm[m] for board, m in self.motor_of]),
                                  pulling)
        for (board, m), turns, pulls in zip(self.motor_of, moved.tolist(), pulling.tolist(), strict=True):
            if pulls:
                board.motors.position[m] = board.target[m] = turns
                board.motors.velocity[m] = 0.0

    def _positions(self) -> np.ndarray:
        return np.array([board.motors.position[m] for board, m in self.motor_of])

    def state(self) -> dict[str, Any]:
        """The true effector (None without a truth) and each slot's axis state and control mode."""
        self._advance(time.monotonic())
        effector = None if self.winches is None else self.winches.effector_mm(self._positions())
        return {"effector_mm": None if effector is None else [float(v) for v in effector],
                "slots": {str(slot): {"state": cs.state_name(cs.AxisState.CLOSED_LOOP_CONTROL if board.closed_loop[m]
                                                             else cs.AxisState.IDLE),
                                      "control_mode": cs.ControlMode(board.control_mode[m]).name.lower()}
                          for slot, (board, m) in zip(self.slots, self.motor_of, strict=True)}}

    async def _clock(self) -> None:
        while True:
            await asyncio.sleep(POLL_PERIOD_S)
            if self.master is not None:
                self._readable()  # as the firmware's loop: what the host sent is read before the clock is judged
            now = time.monotonic()
            self._to_boards(self.core.poll(_ms(now)), now)
            self._flush()

    def _flush(self) -> None:
        out = self.core.drain_host()
        if self.master is None or not out:
            return
        wire = bytearray()
        i = 0
        while i < len(out):  # the core's output is whole frames: sync, seq, type, len, payload, crc
            end = i + rp.OVERHEAD + out[i + 3]
            frame = bytearray(out[i:end])
            i = end
            self.frames_sent += 1
            if self.drop_fraction and self.random.random() < self.drop_fraction:
                self.frames_dropped += 1
                continue
            if self.garble_fraction and self.random.random() < self.garble_fraction:
                frame[self.random.randrange(1, len(frame))] ^= 1 << self.random.randrange(8)
                self.frames_garbled += 1
            wire += frame
        self.pending += wire
        self._write_pending()

    def _write_pending(self) -> None:
        """Write what the pty takes; keep the rest, in order, for when it takes more (a UART's TX buffer)."""
        if self.master is None:
            return
        try:
            written = os.write(self.master, self.pending) if self.pending else 0
        except (BlockingIOError, InterruptedError):
            written = 0
        except OSError:  # nobody has the port open: what the relay sends is lost, as on a real wire
            written = len(self.pending)
        del self.pending[:written]
        loop = asyncio.get_running_loop()
        if self.pending:
            loop.add_writer(self.master, self._write_pending)
        else:
            loop.remove_writer(self.master)


def _ms(monotonic_s: float) -> int:
    return round(monotonic_s * 1000.0)
