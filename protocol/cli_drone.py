"""tetherctl commands for the drone planner: ``drone fly|hold|land|set``.

``fly`` loads a flight from its flags and starts it when the machine is idle, starts a loaded one, resumes a held
one, and changes a flight under way (each flag is a flight parameter, ``--height-mm 2500``). ``hold`` pauses: the
drone slows to rest and hovers. ``land`` turns the flight under way into a landing, or loads a landing when the
machine is idle (the drone hovering where a flight or a stop left it).
"""

from __future__ import annotations

import argparse
import json
import typing
from typing import Any

from pydantic import BaseModel
from rich.console import Console
from rich.text import Text

from tether.planners.drone import FlightResult, FlightUpdate
from tether.protocol import cli
from tether.protocol.client import Client
from tether.protocol.errors import ErrorCode, RpcError
from tether.protocol.messages import JobInfo, StatusResult, TransitionResult


def _add_flight_flags(parser: argparse.ArgumentParser) -> None:
    for name, info in FlightUpdate.model_fields.items():
        flag = "--" + name.replace("_", "-")
        choices = [a for a in typing.get_args(info.annotation) if a is not type(None)]
        literal = [typing.get_args(c) for c in choices if typing.get_origin(c) is typing.Literal]
        if literal:
            parser.add_argument(flag, dest=name, choices=literal[0], help=info.description)
        else:
            parser.add_argument(flag, dest=name, type=cli._finite_float, metavar="X", help=info.description)


def _flight(args: argparse.Namespace) -> dict[str, Any]:
    return {name: getattr(args, name) for name in FlightUpdate.model_fields if getattr(args, name) is not None}


def _show(out: Console, args: argparse.Namespace, result: BaseModel, text: str) -> None:
    if args.json:
        out.print_json(data=result.model_dump(mode="json"), indent=None)
    else:
        out.print(Text(text), soft_wrap=True)


async def _event(client: Client, args: argparse.Namespace, out: Console, event: str) -> int:
    if event == "start" and args.follow:
        return await cli._follow(client, args, out, start=True)
    result = await client.call_typed(event, None, TransitionResult, timeout=args.timeout)
    _show(out, args, result, f"{result.state} (was {result.previous})")
    return cli.EXIT_OK


async def _load(client: Client, args: argparse.Namespace, out: Console, program: dict[str, Any]) -> None:
    job = await client.call_typed("load", {"program": json.dumps(program), "name": program["action"]}, JobInfo,
                                  timeout=args.timeout)
    _show(out, args, job, f"loaded {job.name}: about {job.duration_s:.0f} s")


async def _set(client: Client, args: argparse.Namespace, out: Console, changes: dict[str, Any]) -> None:
    result = await client.call_typed("drone.set", changes, FlightResult, timeout=args.timeout)
    fields = ", ".join(f"{k} = {v}" for k, v in changes.items())
    _show(out, args, result, f"{fields} (stage {result.stage_name})")


async def _status(client: Client, args: argparse.Namespace) -> StatusResult:
    return await client.call_typed("status", None, StatusResult, timeout=args.timeout)


def _refuse(state: str, what: str) -> RpcError:
    return RpcError(ErrorCode.ILLEGAL_TRANSITION, f"cannot {what} while the machine is {state}")


async def _fly(client: Client, args: argparse.Namespace, out: Console) -> int:
    state = (await _status(client, args)).state
    changes = _flight(args)
    if state == "idle":
        await _load(client, args, out, {"action": "fly", **changes})
        return await _event(client, args, out, "start")
    if state not in ("ready", "paused", "running"):
        raise _refuse(state, "fly")
    if changes:
        await _set(client, args, out, changes)
    if state == "running":
        return cli.EXIT_OK
    return await _event(client, args, out, "start" if state == "ready" else "resume")


async def _land(client: Client, args: argparse.Namespace, out: Console) -> int:
    state = (await _status(client, args)).state
    if state == "idle":
        await _load(client, args, out, {"action": "land"})
        return await _event(client, args, out, "start")
    if state not in ("ready", "paused", "running"):
        raise _refuse(state, "land")
    result = await client.call_typed("drone.land", {}, FlightResult, timeout=args.timeout)
    _show(out, args, result, f"landing (stage {result.stage_name})")
    if state == "running":
        return cli.EXIT_OK
    return await _event(client, args, out, "start" if state == "ready" else "resume")


async def _hold(client: Client, args: argparse.Namespace, out: Console) -> int:
    return await _event(client, args, out, "pause")


async def _set_command(client: Client, args: argparse.Namespace, out: Console) -> int:
    changes = _flight(args)
    if not changes:
        raise RpcError(ErrorCode.INVALID_PARAMS, "give at least one flight parameter, such as --speed-mm-s 1500")
    await _set(client, args, out, changes)
    return cli.EXIT_OK


def register(command: cli.CommandFactory) -> None:
    drone = cli.command_group(command("drone"), "drone_command")
    fly = drone("fly", "fly: load and start a flight (idle), start (ready), resume (held) or change it (flying)",
                _fly)
    _add_flight_flags(fly)
    fly.add_argument("--follow", action="store_true", help="when it starts a flight, show it until it ends")
    fly.add_argument("--rate", type=cli._positive_float, default=cli.DEFAULT_RATE_HZ, metavar="HZ",
                     help="status samples a second with --follow")
    drone("hold", "hold: slow to rest and hover (resume with `drone fly`)", _hold)
    land = drone("land", "land: brake, descend and land (loads a landing when idle)", _land)
    land.add_argument("--follow", action="store_true", help="when it starts a landing, show it until it ends")
    land.add_argument("--rate", type=cli._positive_float, default=cli.DEFAULT_RATE_HZ, metavar="HZ")
    _add_flight_flags(drone("set", "change flight parameters now", _set_command))
