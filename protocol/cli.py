"""tetherctl: control tetherd from the command line.

Exit codes: 0 ok; 1 the daemon answered with an error (or the job ended in fault or estop); 2 usage;
3 the daemon cannot be reached or the connection was lost; 130 interrupted.

A command costs what it uses, from process start: a command that makes one call (status, load, start, set...)
goes over a blocking socket and prints plain text, loading neither asyncio, the message models nor rich; the
commands that follow a stream, and those of other modules (``EXTENSIONS``, imported only when one of their
commands runs), load what they need when they run.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import math
import os
import sys
import time
from collections.abc import Awaitable, Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from tether.protocol import connect
from tether.protocol.connect import ConnectError, ConnectionLost, ProtocolError, client_socket_path
from tether.protocol.errors import RpcError
from tether.protocol.states import LATCHED, MOVING
from tether.protocol.summaries import SUMMARIES, TOPICS

if TYPE_CHECKING:
    from pydantic import BaseModel
    from rich.console import Console

    from tether.protocol.client import Client
    from tether.protocol.messages import StatusResult

M = TypeVar("M", bound="BaseModel")

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_NO_DAEMON = 3
EXIT_INTERRUPTED = 130

DEFAULT_TIMEOUT_S = 30.0
DEFAULT_RATE_HZ = 10.0

Params = Callable[[argparse.Namespace], dict[str, Any]]
Runner = Callable[["Client", argparse.Namespace, "Console"], Awaitable[int]]
Offline = Callable[[argparse.Namespace, "Console"], int]
#: A command that sets up what it needs itself (a one-call command's blocking socket; start picks its way).
Plain = Callable[[argparse.Namespace], int]
#: ``command(name, help=None, run=None, offline=None, plain=None)`` adds a subcommand and returns its parser;
#: ``help`` may be left out for a command ``EXTENSIONS`` lists (see command_group).
CommandFactory = Callable[..., argparse.ArgumentParser]

#: Commands other modules add (one machine kind or feature each), with their one-line help: the top-level help
#: lists them, and a module is imported, to ``register(command: CommandFactory)`` its commands, only when one of
#: them is parsed. So ``--help`` and the core commands never load a planner, numpy or rich.
EXTENSIONS: dict[str, dict[str, str]] = {
    "tether.protocol.cli_gcode": {
        "plan": "preflight a G-code file offline: time, cable ranges and speeds, violations",
        "trim": "trim a cable's length during a job (ramped within its limits)",
    },
    "tether.protocol.cli_gait": {
        "walk": "walk in a direction, or stop walking (the robot stays under live control)",
        "move": "walk with a body velocity",
        "reach": "move one foot to a point (mm, body frame); the other feet hold",
        "pose": "stand, sit or rest; optionally a body height and tilt",
        "ik": "solve one leg offline (no daemon): angles, joints and foot for a target in mm, body frame; exit 1 "
              "when it cannot be reached",
    },
    "tether.protocol.cli_lidar": {"lidar": "lidar planner: live range and speed, plots of the scan"},
    "tether.protocol.cli_drone": {"drone": "drone planner: fly, hold, land, change the flight"},
    "tether.protocol.cli_sim": {
        "faults": "list the faults simulated devices can show (tetherd --sim)",
        "inject": "make a simulated device show a fault (tetherd --sim); `clear` ends them",
    },
    "tether.protocol.cli_physics": {"sim": "physics simulation of a legged robot (offline, no daemon)"},
    "tether.protocol.cli_record": {"record": "the flight recorder's files (offline): list, export a job, summary"},
    "tether.protocol.cli_calibrate": {"calibrate": "cable printer calibration: the poses, a fit of anchors and "
                                                   "zeros to encoder readings, and writing it into the settings"},
}


class JobFailed(Exception):
    """A followed job ended in fault or estop."""


# ----- small formatters ----------------------------------------------------------------------------------------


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


def _dump_json(data: Any) -> None:
    """JSON on stdout as it came, indented (the one-call commands)."""
    print(json.dumps(data, indent=2, ensure_ascii=False))


def _print_json(out: Console, data: Any, *, indent: int | None = 2) -> None:
    """JSON through a rich console (the commands that print with rich); indent=None gives one line per document,
    for streams."""
    out.print_json(data=data, indent=indent)


def _print_error(exc: Exception) -> None:
    """The one place errors are shown: the message, then an error reply's data (such as the field path)."""
    lines = [f"error: {exc}"]
    if isinstance(exc, RpcError) and exc.data is not None:
        details = exc.data if isinstance(exc.data, dict) else {"data": exc.data}
        lines += [f"  {key}: {_plain(value)}" for key, value in details.items()]
    print("\n".join(lines), file=sys.stderr)


def _table(title: str, headings: Sequence[str], rows: Sequence[Sequence[str]], align: str,
           caption: str | None = None) -> str:
    """A plain-text table; ``align`` has a letter a column, l (left) or r (right)."""
    widths = [max([len(heading), *(len(row[i]) for row in rows)]) for i, heading in enumerate(headings)]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(c.ljust(w) if a == "l" else c.rjust(w)
                         for c, w, a in zip(cells, widths, align, strict=True)).rstrip()

    lines = [title, line(headings), line(["-" * w for w in widths]), *(line(row) for row in rows)]
    return "\n".join([*lines, caption] if caption else lines)


# ----- renderers of one-call replies: plain text from the reply as it came --------------------------------------


def _render_transition(result: dict[str, Any]) -> str:
    return f"{result['state']} (was {result['previous']})"


def _render_job(result: dict[str, Any]) -> str:
    lines = [f"loaded {result['name']}: {_clock(result['duration_s'])} at speed factor 1"]
    lines += [f"  {key}: {_plain(value)}" for key, value in result.get("summary", {}).items()]
    return "\n".join(lines)


def _render_set(result: dict[str, Any]) -> str:
    return f"{result['path']} = {json.dumps(result['value'])}"


def _render_settings(result: dict[str, Any]) -> str:
    return f"settings from {result['source']}\n{json.dumps(result['settings'], indent=2, ensure_ascii=False)}"


def _render_reload(result: dict[str, Any]) -> str:
    changed = ", ".join(result["changed"]) if result["changed"] else "nothing changed"
    return f"reloaded {result['source']}: {changed}"


def _loop_table(loop: dict[str, Any]) -> str:
    period = loop["period_us"]
    rows = [[what, *(_us(loop[f"{what}_{p}_us"], period) for p in ("p50", "p99", "max"))]
            for what in ("lateness", "work")]
    return _table(
        f"loop {loop['rate_hz']:g} Hz, period {period:,.0f} µs ({loop['event_loop']})", ("", "p50", "p99", "max"),
        rows, "lrrr",
        f"{loop['ticks']:,} ticks, {loop['late_ticks']:,} late, {loop['skipped_ticks']:,} skipped; "
        f"gc {loop['gc_collections']:,} between ticks, {loop['gc_in_tick']:,} inside; "
        f"wakes {loop.get('spin_us', 0.0):,.0f} µs early (timer p99 {loop.get('wake_p99_us', 0.0):,.0f} µs late)")


def _render_status(status: dict[str, Any]) -> str:
    head = [("machine", status["machine"]), ("state", status["state"])]
    if status["reason"]:
        head.append(("reason", status["reason"]))
    head.append(("allowed", ", ".join(status["allowed"]) or "nothing"))
    if job := status["job"]:
        head.append(("job", f"{job['name']}: {job['progress']:.1%}, {_clock(job['elapsed_s'])} of "
                            f"{_clock(job['duration_s'])}, speed factor {job['speed_factor']:g}, "
                            f"rate {job['rate']:+.2f}"))
    else:
        head.append(("job", "none loaded"))
    settings = status["settings"]
    loaded = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(settings["loaded_at"]))
    head.append(("settings", f"{settings['source']} (loaded {loaded})"))
    if settings["last_error"]:
        head.append(("last reload", f"refused: {settings['last_error']}"))
    head += [(f"planner {key}", _plain(value)) for key, value in status["planner"].items()]
    head.append(("uptime", _clock(status["uptime_s"])))
    width = max(len(label) for label, _ in head)
    axes = _table("axes", ("axis", "setpoint", "velocity", "feedback", "unit"), [
        [a["name"], f"{a['setpoint']:.4f}", f"{a['velocity']:.4f}",
         "—" if a["feedback"] is None else f"{a['feedback']:.4f}", a["unit"]] for a in status["axes"]], "lrrrl")
    transports = status["transports"]
    budgets = [f"{t['name']}: {t['wire_budget']}" for t in transports if t.get("wire_budget")]
    links = _table("transports", ("transport", "kind", "state", "reason", "max rate"), [
        [t["name"], t["kind"], t["state"], t["reason"] or "",
         "no wire" if t.get("max_rate_hz") is None else f"{t['max_rate_hz']:,.0f} Hz"] for t in transports],
        "lllll", "\n".join(budgets) or None)
    return "\n\n".join(["\n".join(f"{label:<{width}}  {value}" for label, value in head),
                        _loop_table(status["loop"]), axes, links])


# ----- commands ------------------------------------------------------------------------------------------------


def _no_params(_: argparse.Namespace) -> dict[str, Any]:
    return {}


def _call(args: argparse.Namespace, method: str, params: dict[str, Any]) -> dict[str, Any]:
    return connect.call(args.socket or client_socket_path(), method, params, timeout=args.timeout)


class _Call:
    """A command that is one call: build the params, print the reply. Made on a fresh blocking connection and
    printed as plain text from the reply as it came, so it loads neither asyncio, the message models nor rich."""

    def __init__(self, method: str, render: Callable[[dict[str, Any]], str], params: Params = _no_params) -> None:
        self.method, self.render, self.params = method, render, params

    def __call__(self, args: argparse.Namespace) -> int:
        result = _call(args, self.method, self.params(args))
        if args.json:
            _dump_json(result)
            return EXIT_OK
        try:
            text = self.render(result)
        except (KeyError, TypeError, ValueError) as exc:
            raise ProtocolError(f"reply to {self.method} does not match the protocol: {exc!r}") from None
        print(text)
        return EXIT_OK


class _Rpc(Generic[M]):
    """A command of another module that is one call whose reply a planner's model describes: build the params,
    print the typed result with rich."""

    def __init__(self, method: str, result: type[M], render: Callable[[Console, M], None],
                 params: Params = _no_params) -> None:
        self.method, self.result, self.render, self.params = method, result, render, params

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
        from rich.progress import BarColumn, Progress, TextColumn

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
    from rich.text import Text

    from tether.protocol.client import parse
    from tether.protocol.messages import StatusResult, TransitionResult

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


async def _follow_start(client: Client, args: argparse.Namespace, out: Console) -> int:
    return await _follow(client, args, out, start=True)


_START = _Call("start", _render_transition)


def _start(args: argparse.Namespace) -> int:
    return _connected(args, _follow_start) if args.follow else _START(args)


async def _watch(client: Client, args: argparse.Namespace, out: Console) -> int:
    return await _follow(client, args, out, start=False)


async def _subscribe(client: Client, args: argparse.Namespace, out: Console) -> int:
    from rich.text import Text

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


def _ping(args: argparse.Namespace) -> int:
    sent = time.perf_counter()
    result = _call(args, "ping", {})
    round_trip_ms = (time.perf_counter() - sent) * 1e3
    if args.json:
        _dump_json({**result, "round_trip_ms": round_trip_ms})
    else:
        print(f"tetherd answered in {round_trip_ms:.2f} ms")
    return EXIT_OK


def _call_any(args: argparse.Namespace) -> int:
    _dump_json(_call(args, args.method, args.params))
    return EXIT_OK


def _schema(args: argparse.Namespace, out: Console) -> int:
    from tether.protocol.messages import METHODS, schema_of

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


class _CommandParser(argparse.ArgumentParser):
    """The parser of a command. An ``EXTENSIONS`` command's parser starts empty, with ``load`` set: its module is
    imported, and adds the arguments, only when the command is parsed (``tetherctl walk ...``)."""

    load: Callable[[], None] | None = None

    def parse_known_args(self, args: Iterable[str] | None = None, namespace: Any = None) -> tuple[Any, list[str]]:
        if self.load is not None:
            load, self.load = self.load, None
            load()
        return super().parse_known_args(args, namespace)


def command_group(parent: argparse.ArgumentParser, dest: str) -> CommandFactory:
    """Subcommands of ``parent`` (the top parser, or a command with its own, such as ``tetherctl lidar plot``):
    returns ``command(name, help=None, run=None, offline=None, plain=None)``, which adds one (or fills the parser
    made for an ``EXTENSIONS`` command, whose help it takes when none is given) and returns its parser. A command
    runs one of: ``plain(args)``; ``run(client, args, out)`` on an asyncio connection with a rich console;
    ``offline(args, out)``."""
    subcommands = parent.add_subparsers(dest=dest, required=True, metavar="COMMAND")

    def command(name: str, help: str | None = None, run: Runner | None = None, offline: Offline | None = None,
                plain: Plain | None = None) -> argparse.ArgumentParser:
        sub = subcommands.choices.get(name)
        if sub is None:
            help = help or next((names[name] for names in EXTENSIONS.values() if name in names), None)
            if help is None:
                raise ValueError(f"command {name!r} needs its help (it is not one of EXTENSIONS)")
            sub = subcommands.add_parser(name, help=help, description=help)
            _add_global_options(sub, top=False)
        sub.set_defaults(run=run, offline=offline, plain=plain)
        return sub

    return command


def _extension(command: CommandFactory, module: str, names: dict[str, str]) -> None:
    """The empty parsers of a module's commands: parsing any of them imports the module, which fills them all."""
    parsers = [command(name, help) for name, help in names.items()]

    def load() -> None:
        import importlib

        for parser in parsers:
            assert isinstance(parser, _CommandParser)
            parser.load = None
        importlib.import_module(module).register(command)

    for parser in parsers:
        assert isinstance(parser, _CommandParser)
        parser.load = load


def _definitions(command: CommandFactory) -> list[tuple[Sequence[str], Callable[[], object]]]:
    """What defines each command, in the order the help lists them: (the commands it defines, the definition)."""

    def rate_option(sub: argparse.ArgumentParser) -> None:
        sub.add_argument(
            "--rate",
            metavar="HZ",
            type=_positive_float,
            default=DEFAULT_RATE_HZ,
            help=f"samples a second (default {DEFAULT_RATE_HZ:g})",
        )

    def one_call(name: str, render: Callable[[dict[str, Any]], str], params: Params = _no_params,
                 method: str | None = None, help: str | None = None) -> argparse.ArgumentParser:
        method = method or name
        return command(name, help or SUMMARIES[method], plain=_Call(method, render, params))

    def transition(name: str, params: Params = _no_params) -> argparse.ArgumentParser:
        return one_call(name, _render_transition, params)

    def load() -> None:
        sub = one_call("load", _render_job, lambda a: {"path": os.path.abspath(a.file), "name": a.name})
        sub.add_argument("file", metavar="FILE", help="program file (sent as an absolute path; the daemon reads it)")
        sub.add_argument("--name", help="job name (default: chosen by the daemon)")

    def start() -> None:
        sub = command("start", SUMMARIES["start"], plain=_start)
        sub.add_argument(
            "--follow", action="store_true",
            help="show progress until the job ends; exit 1 if it ends in fault or estop"
        )
        rate_option(sub)

    def resume() -> None:
        sub = transition("resume", lambda a: {"from_journal": a.from_journal})
        sub.add_argument("--from-journal", action="store_true", help="continue an interrupted job from its journal")

    def estop() -> None:
        sub = transition("estop", lambda a: {} if a.reason is None else {"reason": a.reason})
        sub.add_argument("--reason", help="recorded as the machine's reason")

    def set_() -> None:
        sub = one_call("set", _render_set, lambda a: {"path": a.path, "value": a.value})
        sub.add_argument("path", metavar="PATH", help="speed_factor, extrude_factor, or a dotted settings field such "
                                                      "as logging.level")
        sub.add_argument("value", metavar="VALUE", type=json_or_string, help="JSON if it parses, else a string")

    def speed() -> None:
        sub = one_call("speed", _render_set, lambda a: {"path": "speed_factor", "value": a.factor}, method="set",
                       help="set the speed factor")
        sub.add_argument("factor", metavar="FACTOR", type=_finite_float)

    def extrude() -> None:
        sub = one_call("extrude", _render_set, lambda a: {"path": "extrude_factor", "value": a.factor}, method="set",
                       help="set the extrude factor (M221) of the running print, from now on")
        sub.add_argument("factor", metavar="FACTOR", type=_finite_float)

    def subscribe() -> None:
        sub = command("subscribe", "print topic samples as they arrive", _subscribe)
        sub.add_argument("topics", metavar="TOPIC", nargs="+", help=", ".join(TOPICS))
        rate_option(sub)
        sub.add_argument("--count", metavar="N", type=_positive_int, help="exit after N samples")

    def watch() -> None:
        rate_option(command("watch", "live view of the machine until Ctrl-C", _watch))

    def schema() -> None:
        command("schema", "print the JSON Schema of every message (no daemon needed; `call schema` asks the "
                "daemon, planner methods included)", offline=_schema)

    def call() -> None:
        sub = command("call", "call any method, such as one a planner adds", plain=_call_any)
        sub.add_argument("method", metavar="METHOD")
        sub.add_argument(
            "params", metavar="JSON", nargs="?", type=_json_object, default={},
            help="params as a JSON object (default {})"
        )

    definitions: list[tuple[Sequence[str], Callable[[], object]]] = [
        (["ping"], lambda: command("ping", SUMMARIES["ping"], plain=_ping)),
        (["status"], lambda: one_call("status", _render_status)),
        (["load"], load),
        (["start"], start),
        (["pause"], lambda: transition("pause")),
        (["resume"], resume),
        (["reverse"], lambda: transition("reverse")),
        (["stop"], lambda: transition("stop")),
        (["estop"], estop),
        (["clear"], lambda: transition("clear")),
        (["set"], set_),
        (["speed"], speed),
        (["extrude"], extrude),
        (["settings"], lambda: one_call("settings", _render_settings, method="settings.get")),
        (["reload"], lambda: one_call("reload", _render_reload)),
        (["subscribe"], subscribe),
        (["watch"], watch),
        (["schema"], schema),
    ]
    for module, names in EXTENSIONS.items():
        definitions.append((list(names), functools.partial(_extension, command, module, names)))
    definitions.append((["call"], call))
    return definitions


def _command_word(argv: Sequence[str]) -> str | None:
    """The command ``argv`` names, found as the full parser will find it (after the global options), or None
    when there is none or the global options are wrong (the full parser then says what is wrong)."""
    scan = argparse.ArgumentParser(add_help=False, exit_on_error=False)
    _add_global_options(scan, top=True)
    scan.add_argument("command", nargs="?")
    try:
        word: str | None = scan.parse_known_args(argv)[0].command
    except argparse.ArgumentError:
        return None
    return word


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """tetherctl's parser. With ``only``, a command it has, that command alone is defined: making each
    command's parser costs more than a one-call command does (argparse looks up translations for each)."""
    parser = _CommandParser(
        prog="tetherctl",
        description="Control tetherd, the motion-control daemon.",
        epilog="exit codes: 0 ok, 1 error reply or failed job, 2 usage, 3 cannot reach the daemon",
    )
    _add_global_options(parser, top=True)
    definitions = _definitions(command_group(parser, "command"))
    chosen = [d for d in definitions if only in d[0]] or definitions
    for _, define in chosen:
        define()
    return parser


# ----- main ----------------------------------------------------------------------------------------------------


def _console() -> Console:
    from rich.console import Console

    return Console(markup=False)  # no markup: messages and names from the daemon must print as they are


def _connected(args: argparse.Namespace, run: Runner) -> int:
    """``run`` on an asyncio connection, with a rich console."""
    import asyncio

    from tether.protocol.client import Client

    async def connected() -> int:
        async with await Client.connect(args.socket or client_socket_path()) as client:
            return await run(client, args, _console())

    return asyncio.run(connected())


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = build_parser(_command_word(argv)).parse_args(argv)
    except SystemExit as exc:  # --help or a usage error (2): return the code like every other outcome
        return int(exc.code or 0)
    offline: Offline | None = args.offline
    if offline is not None:
        return offline(args, _console())
    plain: Plain | None = args.plain
    try:
        return plain(args) if plain is not None else _connected(args, args.run)
    except KeyboardInterrupt:
        if getattr(args, "follow", False):
            print("stopped following; the job goes on (`tetherctl pause`, `stop` or `estop` to halt it)",
                  file=sys.stderr)
        return EXIT_INTERRUPTED
    except (ConnectError, ConnectionLost) as exc:
        _print_error(exc)
        return EXIT_NO_DAEMON
    except (RpcError, ProtocolError, TimeoutError, JobFailed) as exc:
        _print_error(exc)
        return EXIT_ERROR
