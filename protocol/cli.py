"""tetherctl: control tetherd from the command line.

Exit codes: 0 ok; 1 the daemon answered with an error (or the job ended in fault or estop); 2 usage;
3 the daemon cannot be reached or the connection was lost; 130 interrupted.
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import itertools
import json
import math
import os
import time
from collections.abc import Awaitable, Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Generic, TypeVar

from pydantic import BaseModel
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn
from rich.table import Table
from rich.text import Text

from tether.protocol.client import Client, ConnectError, ConnectionLost, ProtocolError, client_socket_path, parse
from tether.protocol.errors import RpcError
from tether.protocol.messages import (
    METHODS,
    TOPICS,
    JobInfo,
    LoopStats,
    PingResult,
    ReloadResult,
    SetResult,
    SettingsGetResult,
    StatusResult,
    TransitionResult,
    schema_of,
)
from tether.protocol.states import LATCHED, MOVING

M = TypeVar("M", bound=BaseModel)

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_NO_DAEMON = 3
EXIT_INTERRUPTED = 130

DEFAULT_TIMEOUT_S = 30.0
DEFAULT_RATE_HZ = 10.0

Params = Callable[[argparse.Namespace], dict[str, Any]]
Runner = Callable[[Client, argparse.Namespace, Console], Awaitable[int]]
Offline = Callable[[argparse.Namespace, Console], int]
#: ``command(name, help, run=None, offline=None)`` adds a subcommand and returns its parser.
CommandFactory = Callable[..., argparse.ArgumentParser]

#: Modules that add the commands of one machine kind or feature; each has ``register(command: CommandFactory)``.
#: Imported late: they use this module's helpers.
COMMAND_MODULES: tuple[str, ...] = ("tether.protocol.cli_gcode", "tether.protocol.cli_gait",
                                     "tether.protocol.cli_lidar", "tether.protocol.cli_drone",
                                     "tether.protocol.cli_sim", "tether.protocol.cli_physics")

STATE_STYLES = {
    "idle": "dim",
    "ready": "cyan",
    "running": "bold green",
    "paused": "yellow",
    "reversing": "magenta",
    "stopping": "yellow",
    "fault": "bold red",
    "estop": "bold white on red",
}


class JobFailed(Exception):
    """A followed job ended in fault or estop."""


# ----- small formatters ----------------------------------------------------------------------------------------


def _state(state: str) -> Text:
    return Text(state, style=STATE_STYLES.get(state, ""))


def _clock(seconds: float) -> str:
    minutes, secs = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02}:{secs:02}" if hours else f"{minutes}:{secs:02}"


def _us(value: float, period_us: float) -> str:
    share = f" ({value / period_us:.1%})" if period_us > 0 else ""
    return f"{value:,.0f} µs{share}"


def _plain(value: Any) -> str:
    """A value from the daemon as text: strings as they are, anything else as JSON."""
    return value if isinstance(value, str) else json.dumps(value)


def _print_json(out: Console, data: Any, *, indent: int | None = 2) -> None:
    # indent=None gives one line per document, for streams (NDJSON).
    out.print_json(data=data, indent=indent)


def _print_error(err: Console, exc: Exception) -> None:
    """The one place errors are shown: the message, then an error reply's data (such as the field path)."""
    err.print(Text.assemble(("error: ", "bold red"), str(exc)), soft_wrap=True)
    if isinstance(exc, RpcError) and exc.data is not None:
        details = exc.data if isinstance(exc.data, dict) else {"data": exc.data}
        for key, value in details.items():
            err.print(Text(f"  {key}: {_plain(value)}"), soft_wrap=True)


# ----- renderers of results ------------------------------------------------------------------------------------


def _render_transition(out: Console, result: TransitionResult) -> None:
    out.print(Text.assemble(_state(result.state), f" (was {result.previous})"))


def _render_job(out: Console, job: JobInfo) -> None:
    out.print(Text.assemble("loaded ", (job.name, "bold"), f": {_clock(job.duration_s)} at speed factor 1"))
    for key, value in job.summary.items():
        out.print(Text(f"  {key}: {_plain(value)}"))


def _render_set(out: Console, result: SetResult) -> None:
    out.print(Text(f"{result.path} = {json.dumps(result.value)}"))


def _render_settings(out: Console, result: SettingsGetResult) -> None:
    out.print(Text(f"settings from {result.source}", style="dim"))
    _print_json(out, result.settings)


def _render_reload(out: Console, result: ReloadResult) -> None:
    changed = ", ".join(result.changed) if result.changed else "nothing changed"
    out.print(Text(f"reloaded {result.source}: {changed}"))


def _loop_table(loop: LoopStats) -> Table:
    table = Table(title=f"loop {loop.rate_hz:g} Hz, period {loop.period_us:,.0f} µs ({loop.event_loop})")
    for heading in ("", "p50", "p99", "max"):
        table.add_column(heading, justify="right")
    table.add_row(
        "lateness",
        *(_us(v, loop.period_us) for v in (loop.lateness_p50_us, loop.lateness_p99_us, loop.lateness_max_us)),
    )
    table.add_row("work", *(_us(v, loop.period_us) for v in (loop.work_p50_us, loop.work_p99_us, loop.work_max_us)))
    table.caption = (
        f"{loop.ticks:,} ticks, {loop.late_ticks:,} late, {loop.skipped_ticks:,} skipped; "
        f"gc {loop.gc_collections:,} between ticks, {loop.gc_in_tick:,} inside; "
        f"wakes {loop.spin_us:,.0f} µs early (timer p99 {loop.wake_p99_us:,.0f} µs late)"
    )
    return table


def _render_status(out: Console, status: StatusResult) -> None:
    head = Table.grid(padding=(0, 2))
    head.add_column(style="dim")
    head.add_column()
    head.add_row("machine", status.machine)
    head.add_row("state", _state(status.state))
    if status.reason:
        head.add_row("reason", Text(status.reason, style="red"))
    head.add_row("allowed", ", ".join(status.allowed) or "nothing")
    if status.job:
        job = status.job
        head.add_row(
            "job",
            f"{job.name}: {job.progress:.1%}, {_clock(job.elapsed_s)} of {_clock(job.duration_s)}, "
            f"speed factor {job.speed_factor:g}, rate {job.rate:+.2f}",
        )
    else:
        head.add_row("job", "none loaded")
    loaded = datetime.fromtimestamp(status.settings.loaded_at).strftime("%Y-%m-%d %H:%M:%S")
    head.add_row("settings", f"{status.settings.source} (loaded {loaded})")
    if status.settings.last_error:
        head.add_row("last reload", Text(f"refused: {status.settings.last_error}", style="red"))
    for key, value in status.planner.items():
        head.add_row(f"planner {key}", _plain(value))
    head.add_row("uptime", _clock(status.uptime_s))
    out.print(head)

    out.print(_loop_table(status.loop))

    axes = Table(title="axes")
    for heading in ("axis", "setpoint", "velocity", "feedback", "unit"):
        axes.add_column(heading, justify="left" if heading in ("axis", "unit") else "right")
    for axis in status.axes:
        feedback = "—" if axis.feedback is None else f"{axis.feedback:.4f}"
        axes.add_row(axis.name, f"{axis.setpoint:.4f}", f"{axis.velocity:.4f}", feedback, axis.unit)
    out.print(axes)

    transports = Table(title="transports")
    for heading in ("transport", "kind", "state", "reason", "max rate"):
        transports.add_column(heading)
    for transport in status.transports:
        rate = "no wire" if transport.max_rate_hz is None else f"{transport.max_rate_hz:,.0f} Hz"
        transports.add_row(transport.name, transport.kind, transport.state, transport.reason or "", rate)
    budgets = [f"{t.name}: {t.wire_budget}" for t in status.transports if t.wire_budget]
    transports.caption = "\n".join(budgets) or None
    out.print(transports)


# ----- commands ------------------------------------------------------------------------------------------------


def _no_params(_: argparse.Namespace) -> dict[str, Any]:
    return {}


@dataclass(frozen=True)
class _Rpc(Generic[M]):
    """A command that is one call: build the params, print the typed result."""

    method: str
    result: type[M]
    render: Callable[[Console, M], None]
    params: Params = _no_params

    async def __call__(self, client: Client, args: argparse.Namespace, out: Console) -> int:
        result = await client.call_typed(self.method, self.params(args), self.result, timeout=args.timeout)
        if args.json:
            _print_json(out, result.model_dump(mode="json"))
        else:
            self.render(out, result)
        return EXIT_OK


class _ProgressView:
    """A live bar of the job with the machine state, speed factor and loop lateness."""

    def __init__(self, out: Console) -> None:
        self.progress = Progress(
            TextColumn("{task.fields[state]:<9}", markup=False),
            TextColumn("{task.description}", markup=False),
            BarColumn(),
            TextColumn("{task.percentage:>3.0f}%"),
            TextColumn("{task.fields[clock]}", markup=False),
            TextColumn("speed {task.fields[speed]}", markup=False),
            TextColumn("p99 late {task.fields[late]}", markup=False),
            console=out,
        )
        self._task = self.progress.add_task("", total=1.0, state="…", clock="", speed="", late="")

    def update(self, status: StatusResult) -> None:
        job = status.job
        self.progress.update(
            self._task,
            description=job.name if job else "no job",
            completed=job.progress if job else 0.0,
            state=status.state,
            clock=f"{_clock(job.elapsed_s)}/{_clock(job.duration_s)}" if job else "",
            speed=f"{job.speed_factor:g}" if job else "-",
            late=_us(status.loop.lateness_p99_us, status.loop.period_us),
        )


@contextmanager
def _status_view(out: Console, as_json: bool) -> Iterator[Callable[[StatusResult], None]]:
    if as_json:
        yield lambda status: _print_json(out, status.model_dump(mode="json"), indent=None)
        return
    view = _ProgressView(out)
    # Off a terminal rich draws the bar once, when it stops, instead of animating it.
    with view.progress:
        yield view.update


async def _follow(client: Client, args: argparse.Namespace, out: Console, *, start: bool) -> int:
    """Show the status stream; with ``start``, start the job and return when it has ended."""
    # Subscribe first so that even a job that ends at once is seen ending.
    async with await client.subscribe(["status"], args.rate, timeout=args.timeout) as subscription:
        before = None
        if start:
            began = await client.call_typed("start", None, TransitionResult, timeout=args.timeout)
            before = began.previous
        seen_moving = False
        progress = 0.0
        with _status_view(out, args.json) as show:
            while True:
                status = parse(StatusResult, (await anext(subscription)).sample, "status sample")
                show(status)
                progress = status.job.progress if status.job else progress
                if before is None:
                    continue
                # Samples taken before the start still show the old state: they do not end the job.
                if status.state in MOVING:
                    seen_moving = True
                elif seen_moving or status.state != before:
                    break
    if status.state in LATCHED:
        raise JobFailed(f"the job ended in {status.state} at {progress:.0%}: {status.reason or 'no reason given'}")
    if not args.json:
        out.print(Text(f"done: {status.state}, {progress:.0%}"))
    return EXIT_OK


_START = _Rpc("start", TransitionResult, _render_transition)


async def _start(client: Client, args: argparse.Namespace, out: Console) -> int:
    if args.follow:
        return await _follow(client, args, out, start=True)
    return await _START(client, args, out)


async def _watch(client: Client, args: argparse.Namespace, out: Console) -> int:
    return await _follow(client, args, out, start=False)


async def _subscribe(client: Client, args: argparse.Namespace, out: Console) -> int:
    async with await client.subscribe(args.topics, args.rate, timeout=args.timeout) as subscription:
        counter: Iterable[int] = itertools.count() if args.count is None else range(args.count)
        for _ in counter:
            note = await anext(subscription)
            if args.json:
                _print_json(out, note.model_dump(mode="json"), indent=None)
            else:
                missed = f" (missed {note.missed})" if note.missed else ""
                line = Text.assemble((note.topic, "bold"), f"{missed} {json.dumps(note.sample)}")
                out.print(line, soft_wrap=True)
    return EXIT_OK


async def _ping(client: Client, args: argparse.Namespace, out: Console) -> int:
    sent = time.perf_counter()
    result = await client.call_typed("ping", {}, PingResult, timeout=args.timeout)
    round_trip_ms = (time.perf_counter() - sent) * 1e3
    if args.json:
        _print_json(out, {**result.model_dump(mode="json"), "round_trip_ms": round_trip_ms})
    else:
        out.print(f"tetherd answered in {round_trip_ms:.2f} ms")
    return EXIT_OK


async def _call(client: Client, args: argparse.Namespace, out: Console) -> int:
    _print_json(out, await client.call(args.method, args.params, timeout=args.timeout))
    return EXIT_OK


def _schema(args: argparse.Namespace, out: Console) -> int:
    _print_json(out, schema_of(METHODS).model_dump(mode="json"))
    return EXIT_OK


# ----- argument parsing ----------------------------------------------------------------------------------------


def _positive_float(text: str) -> float:
    value = _finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be above 0, not {text}")
    return value


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, not {text}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be above 0, not {text}")
    return value


def _reject_constant(name: str) -> Any:
    # NaN and Infinity are not JSON and could not be sent: treat them as text.
    raise ValueError(name)


def json_or_string(text: str) -> Any:
    """VALUE of `set`: JSON when it parses (0.5, true, null, [1, 2], "quoted"), else the text as it is."""
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except ValueError:
        return text


def _json_object(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text, parse_constant=_reject_constant)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not valid JSON: {exc}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError("params must be a JSON object")
    return value


def _add_global_options(parser: argparse.ArgumentParser, *, top: bool) -> None:
    """On the top parser with their defaults, and again on each command without, so `status --json` works."""

    def default(value: Any) -> Any:
        return value if top else argparse.SUPPRESS

    parser.add_argument(
        "--socket",
        metavar="PATH",
        default=default(None),
        help="tetherd's socket (default: $TETHER_SOCKET, else $XDG_RUNTIME_DIR/tether.sock when it exists and "
        "you are not root, else /run/tether/tether.sock)",
    )
    parser.add_argument(
        "--json",
        action="store_true",
        default=default(False),
        help="print the result as JSON (streams: one JSON object a line)",
    )
    parser.add_argument(
        "--timeout",
        metavar="S",
        type=_positive_float,
        default=default(DEFAULT_TIMEOUT_S),
        help=f"seconds to wait for each reply (default {DEFAULT_TIMEOUT_S:g})",
    )


def command_group(parent: argparse.ArgumentParser, dest: str) -> CommandFactory:
    """Subcommands of ``parent`` (the top parser, or a command with its own, such as ``tetherctl lidar plot``):
    returns ``command(name, help, run=None, offline=None)``, which adds one and returns its parser."""
    subcommands = parent.add_subparsers(dest=dest, required=True, metavar="COMMAND")

    def command(name: str, help: str, run: Runner | None = None, offline: Offline | None = None
                ) -> argparse.ArgumentParser:
        sub = subcommands.add_parser(name, help=help, description=help)
        _add_global_options(sub, top=False)
        sub.set_defaults(run=run, offline=offline)
        return sub

    return command


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tetherctl",
        description="Control tetherd, the motion-control daemon.",
        epilog="exit codes: 0 ok, 1 error reply or failed job, 2 usage, 3 cannot reach the daemon",
    )
    _add_global_options(parser, top=True)
    command = command_group(parser, "command")

    def rate_option(sub: argparse.ArgumentParser) -> None:
        sub.add_argument(
            "--rate",
            metavar="HZ",
            type=_positive_float,
            default=DEFAULT_RATE_HZ,
            help=f"samples a second (default {DEFAULT_RATE_HZ:g})",
        )

    def transition(name: str, params: Params = _no_params) -> argparse.ArgumentParser:
        return command(name, METHODS[name].summary, _Rpc(name, TransitionResult, _render_transition, params))

    command("ping", METHODS["ping"].summary, _ping)
    command("status", METHODS["status"].summary, _Rpc("status", StatusResult, _render_status))

    load = command(
        "load",
        METHODS["load"].summary,
        _Rpc("load", JobInfo, _render_job, lambda a: {"path": os.path.abspath(a.file), "name": a.name}),
    )
    load.add_argument("file", metavar="FILE", help="program file (sent as an absolute path; the daemon reads it)")
    load.add_argument("--name", help="job name (default: chosen by the daemon)")

    start = command("start", METHODS["start"].summary, _start)
    start.add_argument(
        "--follow", action="store_true", help="show progress until the job ends; exit 1 if it ends in fault or estop"
    )
    rate_option(start)

    transition("pause")
    resume = transition("resume", lambda a: {"from_journal": a.from_journal})
    resume.add_argument("--from-journal", action="store_true", help="continue an interrupted job from its journal")
    transition("reverse")
    transition("stop")
    estop = transition("estop", lambda a: {} if a.reason is None else {"reason": a.reason})
    estop.add_argument("--reason", help="recorded as the machine's reason")
    transition("clear")

    set_ = command(
        "set", METHODS["set"].summary, _Rpc("set", SetResult, _render_set, lambda a: {"path": a.path, "value": a.value})
    )
    set_.add_argument("path", metavar="PATH", help="speed_factor, or a dotted settings field such as logging.level")
    set_.add_argument("value", metavar="VALUE", type=json_or_string, help="JSON if it parses, else a string")

    speed = command(
        "speed",
        "set the speed factor",
        _Rpc("set", SetResult, _render_set, lambda a: {"path": "speed_factor", "value": a.factor}),
    )
    speed.add_argument("factor", metavar="FACTOR", type=_finite_float)

    command("settings", METHODS["settings.get"].summary, _Rpc("settings.get", SettingsGetResult, _render_settings))
    command("reload", METHODS["reload"].summary, _Rpc("reload", ReloadResult, _render_reload))

    subscribe = command("subscribe", "print topic samples as they arrive", _subscribe)
    subscribe.add_argument("topics", metavar="TOPIC", nargs="+", help=", ".join(TOPICS))
    rate_option(subscribe)
    subscribe.add_argument("--count", metavar="N", type=_positive_int, help="exit after N samples")

    watch = command("watch", "live view of the machine until Ctrl-C", _watch)
    rate_option(watch)

    command(
        "schema",
        "print the JSON Schema of every message (no daemon needed; "
        "`call schema` asks the daemon, planner methods included)",
        offline=_schema,
    )

    for module in COMMAND_MODULES:
        importlib.import_module(module).register(command)

    call = command("call", "call any method, such as one a planner adds", _call)
    call.add_argument("method", metavar="METHOD")
    call.add_argument(
        "params", metavar="JSON", nargs="?", type=_json_object, default={}, help="params as a JSON object (default {})"
    )
    return parser


# ----- main ----------------------------------------------------------------------------------------------------


async def _connected(args: argparse.Namespace, out: Console) -> int:
    run: Runner = args.run
    async with await Client.connect(args.socket or client_socket_path()) as client:
        return await run(client, args, out)


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help or a usage error (2): return the code like every other outcome
        return int(exc.code or 0)
    # No markup: messages and names from the daemon must print as they are.
    out, err = Console(markup=False), Console(stderr=True, markup=False)
    offline: Offline | None = args.offline
    if offline is not None:
        return offline(args, out)
    try:
        return asyncio.run(_connected(args, out))
    except KeyboardInterrupt:
        if getattr(args, "follow", False):
            err.print("stopped following; the job goes on (`tetherctl pause`, `stop` or `estop` to halt it)")
        return EXIT_INTERRUPTED
    except (ConnectError, ConnectionLost) as exc:
        _print_error(err, exc)
        return EXIT_NO_DAEMON
    except (RpcError, ProtocolError, TimeoutError, JobFailed) as exc:
        _print_error(err, exc)
        return EXIT_ERROR
