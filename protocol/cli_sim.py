"""``tetherctl faults`` and ``tetherctl inject``: make a simulated device show a fault (tetherd --sim only)."""

from __future__ import annotations

import argparse
from typing import Any

from rich.console import Console
from rich.table import Table
from rich.text import Text

from tether.protocol.cli import CommandFactory, _finite_float, _print_json
from tether.protocol.client import Client
from tether.protocol.errors import ErrorCode, RpcError

EXIT_OK = 0


def _address(text: str) -> int | str:
    """A CAN node or servo channel is a number; other addresses are names."""
    try:
        return int(text)
    except ValueError:
        return text


async def _call(client: Client, method: str, params: dict[str, Any] | None, timeout: float) -> dict[str, Any]:
    try:
        result: dict[str, Any] = await client.call(method, params, timeout=timeout)
    except RpcError as exc:
        if exc.code == ErrorCode.METHOD_NOT_FOUND:
            raise RpcError(exc.code, "tetherd is not running with --sim: it drives real devices, nothing injects "
                           "faults") from None
        raise
    return result


async def _faults(client: Client, args: argparse.Namespace, out: Console) -> int:
    result = await _call(client, "sim.faults", None, args.timeout)
    if args.json:
        _print_json(out, result)
        return EXIT_OK
    table = Table(title="faults the simulated devices can show (tetherctl inject TRANSPORT FAULT)")
    for heading in ("transport", "fault", "what it does"):
        table.add_column(heading)
    for transport, faults in result["transports"].items():
        for fault, what in faults.items():
            table.add_row(transport, fault, what)
    out.print(table)
    return EXIT_OK


async def _inject(client: Client, args: argparse.Namespace, out: Console) -> int:
    params = {"transport": args.transport, "fault": args.fault, "address": args.address, "value": args.value}
    result = await _call(client, "sim.inject", params, args.timeout)
    if args.json:
        _print_json(out, result)
    else:
        out.print(Text.assemble((f"{result['transport']}: ", "bold"), result["detail"]))
    return EXIT_OK


def register(command: CommandFactory) -> None:
    command("faults", run=_faults)
    inject = command("inject", run=_inject)
    inject.add_argument("transport", metavar="TRANSPORT", help="a simulated transport, as named in the settings")
    inject.add_argument("fault", metavar="FAULT", help="a fault `tetherctl faults` lists, or clear")
    inject.add_argument("--address", type=_address, help="the device (a CAN node id, a channel); default: all")
    inject.add_argument("--value", type=_finite_float, help="the fault's amount (a share of frames, error bits)")
