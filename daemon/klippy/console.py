"""G-code from the console and from Moonraker (``gcode/script``), run on tether's machine.

Moves are never sent to the axes from here: a script's moves become one small G-code program, loaded and started
as a job, so they get the preflight, the planner and the limits layer a print gets. While a job runs, anything
that would move is refused with Klipper's kind of error text (nothing is queued behind a print); the live
controls (M220, M221, PAUSE, RESUME, CANCEL_PRINT, M112) act on the running job.
"""

from __future__ import annotations

import asyncio
import logging
import os
import re
from collections.abc import Awaitable, Callable
from importlib.metadata import version
from typing import TYPE_CHECKING, Any

from tether.daemon.klippy.gcode import Command, GcodeSyntaxError, parse_script
from tether.daemon.klippy.machine import Geometry, Modal, PrintJob
from tether.daemon.programs import checked_program, program_dirs
from tether.protocol.errors import RpcError
from tether.protocol.states import LATCHED, MOVING, State

if TYPE_CHECKING:
    from tether.daemon.service import Service

log = logging.getLogger(__name__)

#: How often a console job's end is looked for.
POLL_S = 0.02
#: Commands that move the machine (a job of their own).
MOTION = frozenset({"G0", "G1", "G28", "G4"})
#: Commands that only change how the next moves read: they join the moves around them in one job.
MODAL = frozenset({"G90", "G91", "M82", "M83", "G92"})
HEATERS = frozenset({"M104", "M109", "M140", "M190", "M106", "M107", "M141", "M191", "TEMPERATURE_WAIT",
                     "SET_HEATER_TEMPERATURE"})
HELP = {
    "G0/G1": "move (X Y Z E F), through the planner and limits as a one-command job",
    "G28": "travel to the home position", "G90/G91": "absolute / relative moves", "M82/M83": "absolute / "
    "relative extrusion", "G92": "set the position", "G4": "dwell (P ms)", "M114": "report the position",
    "M220": "speed factor, live on a running print", "M221": "extrusion factor, live on a running print",
    "M112": "emergency stop (latched in tether)", "M117": "display message", "M400": "wait for moves",
    "SDCARD_PRINT_FILE": "load FILENAME from the gcodes folder and start it", "SDCARD_RESET_FILE": "unload it",
    "PAUSE": "pause the print", "RESUME": "resume it", "CANCEL_PRINT": "cancel it",
    "FIRMWARE_RESTART": "clear tether's e-stop or fault", "TETHER_TRIM": "trim a cable: CABLE= MM= [RELATIVE=0]",
    "GET_POSITION": "positions and cable lengths", "STATUS": "tether's state",
}


#: Lines before the console's moves in the program it runs (modes and the move to where the effector is).
PROGRAM_HEAD_LINES = 3
_LINE = re.compile(r"\bline (\d+)\b")


def _named_line(message: str, pending: list[str], head: int) -> str:
    """A preflight refusal names a line of the program the console built: name the command that was typed."""
    def typed(match: re.Match[str]) -> str:
        index = int(match.group(1)) - head - 1
        if not 0 <= index < len(pending):
            return match.group(0)
        source = pending[index].partition(" ; ")[2] or pending[index]
        return f"{match.group(0)} ('{source}')"

    return _LINE.sub(typed, message, count=1)


class ConsoleError(Exception):
    """A command that failed: its message is what Klipper's console would show after ``!!``."""


class Console:
    def __init__(self, service: Service, geometry: Geometry, gcodes_dir: Callable[[], str | None],
                 respond: Callable[[str], None]) -> None:
        self.service = service
        self.geometry = geometry
        self.gcodes_dir = gcodes_dir
        self.respond = respond
        self.modal = Modal(feed_mm_s=service.settings.klippy.console_feed_mm_s)
        self.job: PrintJob | None = None
        self._lock = asyncio.Lock()  # one script at a time, as Klipper's G-code queue
        self._pending: list[str] = []  # the current script's moves, as program lines
        self._target: list[float] | None = None  # where the pending moves end (G-code frame, x y z e)
        self._moves = False  # whether the pending ones go anywhere (a move to where the effector is does not)
        self._handlers: dict[str, Callable[[Command], Awaitable[None]]] = {
            "G0": self._move, "G1": self._move, "G28": self._home, "G4": self._dwell,
            "G90": self._modes, "G91": self._modes, "M82": self._modes, "M83": self._modes, "G92": self._set_position,
            "M114": self._report_position, "GET_POSITION": self._report_position, "M220": self._speed,
            "M221": self._flow, "M112": self._estop, "M117": self._display, "M118": self._echo, "RESPOND": self._echo,
            "M400": self._nothing, "M105": self._temperatures, "M115": self._firmware, "HELP": self._help,
            "STATUS": self._status, "SDCARD_PRINT_FILE": self.print_file, "SDCARD_RESET_FILE": self._reset_file,
            "PAUSE": self._pause, "RESUME": self._resume, "CANCEL_PRINT": self._cancel,
            "FIRMWARE_RESTART": self._restart, "RESTART": self._restart, "TETHER_TRIM": self._trim,
        }

    # ----- scripts ---------------------------------------------------------------------------------------------

    async def run(self, script: str) -> None:
        """Run a script in order; ConsoleError on the first command that fails (the rest are not run)."""
        try:
            commands = parse_script(script)
        except GcodeSyntaxError as exc:
            raise ConsoleError(str(exc)) from None
        if any(command.name == "M112" for command in commands):  # never behind a move in progress
            await self._estop(commands[0])
            return
        async with self._lock:
            try:
                for command in commands:
                    await self._one(command)
                await self._flush()
            finally:
                self._pending, self._target, self._moves = [], None, False

    async def _one(self, command: Command) -> None:
        if command.name not in MOTION and command.name not in MODAL:
            await self._flush()  # what came before runs first, in order
        handler = self._handlers.get(command.name)
        if handler is None:
            if command.name in HEATERS:
                raise ConsoleError(f"{command.name}: tether controls no heaters; this printer has none to set")
            raise ConsoleError(f'Unknown command:"{command.name}"')
        await handler(command)

    async def call(self, method: str, **params: Any) -> Any:
        try:
            return await self.service.call(method, params)
        except RpcError as exc:
            raise ConsoleError(exc.message) from None

    # ----- motion ----------------------------------------------------------------------------------------------

    def _busy_check(self, command: Command) -> None:
        snap = self.service.snapshot
        if snap.state in LATCHED:
            raise ConsoleError(f"{command.line}: the printer is in {snap.state.value} ({snap.reason}); "
                               "FIRMWARE_RESTART clears it")
        if snap.job is not None and not self._pending and snap.state is not State.IDLE:
            raise ConsoleError(f"Printer is busy: {command.line} refused while {snap.job.name} is {snap.state.value} "
                               "(tether runs one job at a time: CANCEL_PRINT or SDCARD_RESET_FILE first)")

    def _here(self) -> list[float]:
        if self._target is not None:
            return list(self._target)
        snap = self.service.snapshot
        return [*(float(v) for v in self.geometry.effector_mm(snap)), self.geometry.e_mm(snap)]

    async def _move(self, command: Command) -> None:
        self._busy_check(command)
        feed = command.number("F")
        if feed is not None:
            if feed <= 0:
                raise ConsoleError(f"Invalid speed in '{command.line}'")
            self.modal.feed_mm_s = feed / 60.0
        here = self._here()
        target = list(here)
        moved = False
        for i, axis in enumerate("XYZE"):
            value = command.number(axis)
            if value is None:
                continue
            moved = True
            if axis == "E":
                delta = value if not self.modal.absolute_extrude else value + self.modal.homing_origin_mm[3] - here[3]
                target[3] = here[3] + delta * self.modal.extrude_factor
            elif self.modal.absolute_coordinates:
                target[i] = value + self.modal.homing_origin_mm[i]
            else:
                target[i] = here[i] + value
        if not moved:
            return
        self._moves = self._moves or any(abs(a - b) > 1e-4 for a, b in zip(target, here, strict=True))
        words = " ".join(f"{a}{v:.4f}" for a, v in zip("XYZ", target[:3], strict=True))
        e_words = f" E{target[3] - here[3]:.5f}" if target[3] != here[3] else ""
        self._pending.append(f"G1 {words}{e_words} F{self.modal.feed_mm_s * 60.0:.3f} ; {command.line}")
        self._target = target

    async def _home(self, command: Command) -> None:
        self._busy_check(command)
        axes = [a for a in "XYZ" if a in command.params] or list("XYZ")
        self._pending.append(f"G28 {' '.join(axes)} ; {command.line}")
        home = [h - o for h, o in zip(self.geometry.options.home_mm, self.geometry.options.origin_mm, strict=True)]
        target = self._here()
        for axis in axes:
            i = "XYZ".index(axis)
            target[i] = home[i]
            self.modal.homing_origin_mm[i] = 0.0
        self._moves = self._moves or any(abs(a - b) > 1e-4 for a, b in zip(target, self._here(), strict=True))
        self._target = target

    async def _dwell(self, command: Command) -> None:
        self._busy_check(command)
        ms = command.number("P", 0.0) or 0.0
        if ms < 0:
            raise ConsoleError(f"Invalid dwell in '{command.line}'")
        self._pending.append(f"G4 P{ms:.0f} ; {command.line}")
        self._moves = self._moves or ms > 0
        self._target = self._here()

    async def _flush(self) -> None:
        """The pending moves as one job: load (preflight), start, and wait for its end. The preflight reads a
        program from home, the job runs from where the effector is: the program's first move goes to that point,
        so the checks follow the path the job will take (at run time that move has no length)."""
        pending, moves = self._pending, self._moves
        self._pending, self._target, self._moves = [], None, False
        if not pending or not moves:
            return
        snap = self.service.snapshot
        start = " ".join(f"{a}{v:.4f}" for a, v in zip("XYZ", self.geometry.effector_mm(snap), strict=True))
        program = f"G90\nM83\nG1 {start} ; from where the effector is\n" + "\n".join(pending) + "\n"
        try:
            await self.call("load", program=program, name="console")
        except ConsoleError as exc:
            raise ConsoleError(_named_line(str(exc), pending, PROGRAM_HEAD_LINES)) from None
        await self.call("start")
        await self._apply_speed()
        while True:
            await asyncio.sleep(POLL_S)
            snap = self.service.snapshot
            if snap.state in LATCHED:
                raise ConsoleError(f"the move stopped: {snap.state.value}: {snap.reason}")
            if snap.job is None and snap.state not in MOVING:
                return

    async def _apply_speed(self) -> None:
        if self.modal.speed_factor != 1.0:
            await self.call("set", path="speed_factor", value=self.modal.speed_factor)

    # ----- modes and reports -----------------------------------------------------------------------------------

    async def _modes(self, command: Command) -> None:
        if command.name in ("G90", "G91"):
            self.modal.absolute_coordinates = command.name == "G90"
        else:
            self.modal.absolute_extrude = command.name == "M82"

    async def _set_position(self, command: Command) -> None:
        here = self._here()
        named = [(i, command.number(a)) for i, a in enumerate("XYZE") if a in command.params]
        for i, value in named or [(i, 0.0) for i in range(4)]:
            self.modal.homing_origin_mm[i] = here[i] - (value or 0.0)

    async def _report_position(self, command: Command) -> None:
        here = self._here()
        gcode = [p - o for p, o in zip(here, self.modal.homing_origin_mm, strict=True)]
        self.respond(" ".join(f"{a}:{v:.3f}" for a, v in zip("XYZE", gcode, strict=True)))
        if command.name == "GET_POSITION":
            snap = self.service.snapshot
            cables = " ".join(f"{c}:{v:.3f}" for c, v in zip(self.geometry.options.cables,
                                                              self.geometry.lengths_mm(snap), strict=True))
            self.respond(f"toolhead: {' '.join(f'{a}:{v:.4f}' for a, v in zip('XYZE', here, strict=True))}")
            self.respond(f"cables (mm): {cables}")

    async def _speed(self, command: Command) -> None:
        percent = command.number("S")
        if percent is None:
            self.respond(f"// speed factor {self.modal.speed_factor * 100.0:g}%")
            return
        factor = percent / 100.0
        snap = self.service.snapshot
        if snap.job is not None and snap.state in MOVING:
            result = await self.call("set", path="speed_factor", value=factor)
            factor = float(result.value)
        elif not 0.01 <= factor <= 100.0:
            raise ConsoleError(f"M220 S{percent:g}: the speed factor must lie from 1 to 10000 %")
        self.modal.speed_factor = factor

    async def _flow(self, command: Command) -> None:
        percent = command.number("S")
        if percent is None:
            self.respond(f"// extrude factor {self.modal.extrude_factor * 100.0:g}%")
            return
        factor = percent / 100.0
        snap = self.service.snapshot
        if snap.job is not None and snap.state is not State.IDLE:
            # A print's: live from now on (the planner's bounds apply); console moves scale their own E.
            result = await self.call("set", path="extrude_factor", value=factor)
            factor = float(result.value)
        elif percent <= 0:
            raise ConsoleError(f"M221 S{percent:g}: the extrude factor must be positive")
        self.modal.extrude_factor = factor

    async def _estop(self, command: Command) -> None:
        await self.call("estop", reason="M112 from the console")

    async def _display(self, command: Command) -> None:
        self.modal.message = command.message or None

    async def _echo(self, command: Command) -> None:
        text = command.message or command.params.get("MSG", "")
        self.respond(f"echo: {text}" if command.name == "M118" else text)

    async def _nothing(self, command: Command) -> None:
        return

    async def _temperatures(self, command: Command) -> None:
        self.respond("// tether controls no heaters: no temperature to report")

    async def _firmware(self, command: Command) -> None:
        self.respond(f"FIRMWARE_NAME:tether FIRMWARE_VERSION:{version('tether')} "
                     f"MACHINE:{self.service.settings.machine.name}")

    async def _help(self, command: Command) -> None:
        for name, text in HELP.items():
            self.respond(f"{name}: {text}")

    async def _status(self, command: Command) -> None:
        snap = self.service.snapshot
        self.respond(f"// tether {self.service.settings.machine.name}: {snap.state.value}"
                     + (f" ({snap.reason})" if snap.reason else "") + (f", job {snap.job.name}" if snap.job else ""))

    async def _trim(self, command: Command) -> None:
        cable = command.params.get("CABLE")
        mm = command.number("MM")
        if cable is None or mm is None:
            raise ConsoleError(f"{command.line}: TETHER_TRIM needs CABLE= and MM=")
        relative = command.params.get("RELATIVE", "1") not in ("0", "false", "False")
        result = await self.call("trim", cable=cable, mm=mm, relative=relative)
        self.respond("// trims (mm): " + " ".join(f"{c}:{v:+.3f}" for c, v in result.trims_mm.items()))

    # ----- the print -------------------------------------------------------------------------------------------

    async def print_file(self, command: Command) -> None:
        """SDCARD_PRINT_FILE FILENAME=...: the file in Moonraker's gcodes folder, loaded (preflight) and started."""
        name = command.params.get("FILENAME", "").strip()
        if not name:
            raise ConsoleError("SDCARD_PRINT_FILE needs FILENAME=")
        if self.job is not None and self.job.active:
            raise ConsoleError("SD busy")
        folder = self.gcodes_dir()
        if folder is None:
            raise ConsoleError("SDCARD_PRINT_FILE: klippy.gcodes_dir is not set in tether's settings")
        settings = self.service.settings
        folders = program_dirs(settings.server.program_dirs, self.service.source)
        if not any(os.path.realpath(folder) == str(f) or
                   os.path.realpath(folder).startswith(str(f) + os.sep) for f in folders):
            raise ConsoleError(f"SDCARD_PRINT_FILE: {folder} is not among tether's program folders "
                               f"({', '.join(map(str, folders))}); add it to server.program_dirs")
        try:
            path = checked_program(os.path.join(folder, name.lstrip("/")), folders, settings.server.max_program_bytes)
        except RpcError as exc:
            raise ConsoleError(f"Unable to open file: {exc.message}") from None
        job = PrintJob(filename=name.lstrip("/"), path=path, size_bytes=os.path.getsize(path))
        self.respond(f"// tether: reading {job.filename} (preflight)")
        await self.call("load", path=path, name=job.filename)
        await self.call("start")
        view = self.service.snapshot.job
        job.job_id = view.id if view is not None else None
        self.job = job
        await self._apply_speed()
        if self.modal.extrude_factor != 1.0:  # the print's own E is unscaled: M221 applies live, as on Klipper
            await self.call("set", path="extrude_factor", value=self.modal.extrude_factor)
        self.respond(f"File opened:{job.filename} Size:{job.size_bytes}")
        self.respond("File selected")

    async def _reset_file(self, command: Command) -> None:
        snap = self.service.snapshot
        if self.job is not None and self.job.active and snap.state in MOVING:
            raise ConsoleError("SD busy")
        if snap.job is not None and snap.state is State.READY:
            await self.call("stop")
        self.job = None

    async def _pause(self, command: Command) -> None:
        await self.pause()

    async def _resume(self, command: Command) -> None:
        await self.resume()

    async def _cancel(self, command: Command) -> None:
        await self.cancel()

    async def pause(self) -> None:
        snap = self.service.snapshot
        if snap.state is State.PAUSED:
            raise ConsoleError("Print already paused")
        if snap.job is None or snap.state not in MOVING:
            raise ConsoleError("Print is not running: nothing to pause")
        await self.call("pause")
        if self.job is not None:
            self.job.state = "paused"

    async def resume(self) -> None:
        snap = self.service.snapshot
        if snap.state not in (State.PAUSED, State.READY) or snap.job is None:
            raise ConsoleError("Print is not paused, resume aborted")
        await self.call("resume")
        if self.job is not None and snap.job.id == self.job.job_id:
            # tether keeps a job through a fault: unlike Klipper's, a print in error continues where it stopped.
            self.job.state, self.job.message = "printing", ""

    async def cancel(self) -> None:
        snap = self.service.snapshot
        if snap.job is None:
            if self.job is not None and self.job.active:
                self.job.state = "cancelled"
            return
        if self.job is not None:
            self.job.cancel_requested = True
        await self.call("stop")
        if self.job is not None and snap.job.id == self.job.job_id and not self.job.active:
            self.job.state = "cancelled"  # a print in error, loaded again after the fault was cleared

    async def _restart(self, command: Command) -> None:
        snap = self.service.snapshot
        if snap.state in LATCHED:
            await self.call("clear")
            self.respond(f"// tether: {snap.state.value} cleared")
        else:
            self.respond("// tether: nothing to restart (not in e-stop or fault)")
