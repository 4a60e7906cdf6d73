"""``tetherd --sim``: every transport whose class has a protocol-level simulator (``Transport.simulator``) is
driven through it, so its real encoders and decoders run against simulated devices; every other transport is
replaced by the ``sim`` transport. Simulators survive reloads that leave their transport and axes alone, and stop
when the daemon does. ``sim.inject`` makes one show a fault.

``SimulatorHost`` runs them on the event loop it is called on. tetherd runs one in a process of its own
(``simulator_process``), with ``slcan``: a python-can virtual bus is reachable only inside its process, so each
is served as an SLCAN adapter on a pty (``sim/slcan.py``) and its transport opens that, as it would a CANable.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict, Field

from tether.daemon.plugins import transport_class
from tether.daemon.settings import Settings, SettingsError, TransportSection, simulated
from tether.daemon.transports.base import Simulator, bound_axes
from tether.protocol.messages import MethodSpec, NoParams

if TYPE_CHECKING:
    from tether.daemon.sim.slcan import SlcanBridge

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Running:
    key: str  # what the simulator was built from: the transport's section and its axes
    simulator: Simulator
    section: TransportSection  # the transport, pointed at the simulator
    bridge: SlcanBridge | None = None  # what the transport opens instead of the simulator's virtual bus


@dataclass
class Prepared:
    settings: Settings  # what the daemon runs: simulated transports point at their simulators
    running: dict[str, Running]
    started: list[Running] = field(default_factory=list)  # new in this preparation


class SimulatorHost:
    def __init__(self, *, slcan: bool = False) -> None:
        self.running: dict[str, Running] = {}
        self.slcan = slcan  # serve python-can virtual buses as SLCAN adapters, for transports in another process

    async def prepare(self, settings: Settings, source: str = "--sim") -> Prepared:
        """Start the simulators ``settings`` needs that are not running yet. Nothing running is stopped until
        ``commit``; ``discard`` undoes this."""
        prepared = Prepared(settings, {})
        try:
            for name, section in settings.transports.items():
                await self._prepare_one(prepared, settings, name, section)
        except Exception as exc:
            await self.discard(prepared)
            raise SettingsError(source, [(f"transports.{name}", f"its simulator did not start: {exc}")]) from exc
        replaced = {name: running.section for name, running in prepared.running.items()}
        prepared.settings = simulated(settings, replaced)
        return prepared

    async def _prepare_one(self, prepared: Prepared, settings: Settings, name: str, section: TransportSection) -> None:
        cls = transport_class(section.kind)
        axes = [binding for _, binding in bound_axes(settings.axes, name)]
        key = json.dumps([section.model_dump(mode="json"),
                          [[a.name, a.address, cls.simulated_device(a.settings)] for a in axes]], sort_keys=True)
        current = self.running.get(name)
        if current is not None and current.key == key:
            prepared.running[name] = current
            return
        simulator = (cls.simulator(name, cls.Options.model_validate(section.options), axes, settings)
                     if axes else None)
        if simulator is None:
            return
        reached = (await simulator.start()).model_dump(mode="json")
        bridge = None
        if self.slcan and reached.get("interface") == "virtual":
            # Imported here: python-can costs every process that imports this module 35 ms at start-up (tetherd,
            # the simulators), and only a CAN simulator reached through slcan needs it.
            from tether.daemon.sim.slcan import SlcanBridge

            bridge = SlcanBridge(str(reached["channel"]), int(reached["bitrate"]))
            try:
                reached |= {"interface": "slcan", "channel": await bridge.start()}
            except Exception:
                await _stop(Running(key, simulator, section, bridge))
                raise
        running = Running(key, simulator, TransportSection(kind=section.kind, options=reached), bridge)
        prepared.started.append(running)
        prepared.running[name] = running

    async def commit(self, prepared: Prepared) -> None:
        """The daemon now runs ``prepared.settings``: stop the simulators it no longer uses."""
        kept = {id(r.simulator) for r in prepared.running.values()}
        old, self.running = self.running, prepared.running
        for running in old.values():
            if id(running.simulator) not in kept:
                await _stop(running)

    async def discard(self, prepared: Prepared) -> None:
        for running in prepared.started:
            await _stop(running)
        prepared.started = []

    async def stop(self) -> None:
        for running in self.running.values():
            await _stop(running)
        self.running = {}

    def inject(self, transport: str, fault: str, address: int | str | None, value: float | None) -> str:
        running = self.running.get(transport)
        if running is None:
            known = ", ".join(sorted(self.running)) or "none"
            raise LookupError(f"no simulator for transport {transport!r} (simulated transports: {known})")
        detail = running.simulator.inject(fault, address, value)
        log.warning("sim: %s: %s", transport, detail)
        return detail

    def faults(self) -> dict[str, dict[str, str]]:
        return {name: dict(running.simulator.FAULTS) for name, running in self.running.items()}

    def state(self) -> dict[str, dict[str, Any]]:
        return {name: running.simulator.state() for name, running in self.running.items()}


async def _stop(running: Running) -> None:
    """The bridge first: the transport loses the adapter before the simulated devices go."""
    for part in (running.bridge, running.simulator):
        if part is None:
            continue
        try:
            await part.stop()
        except Exception:
            log.exception("stopping %s", type(part).__name__)


# ----- the sim.* methods ---------------------------------------------------------------------------------------


class InjectParams(BaseModel):
    model_config = ConfigDict(extra="forbid")

    transport: str = Field(description="the simulated transport, as named in the settings")
    fault: str = Field(description="one of the simulator's faults (sim.faults lists them); clear ends them")
    address: int | str | None = Field(None, description="the device (a CAN node, a servo channel); none: all")
    value: float | None = Field(None, description="the fault's amount: a share of frames, error bits")


class InjectResult(BaseModel):
    transport: str
    fault: str
    detail: str = Field(description="what the simulator now does")


class FaultsResult(BaseModel):
    transports: dict[str, dict[str, str]] = Field(description="per simulated transport: fault -> what it does")


class SimStateResult(BaseModel):
    transports: dict[str, dict[str, Any]] = Field(description="per simulated transport: what its devices show now "
                                                  "(a true cable machine's effector, each ODrive node's or relay "
                                                  "slot's state and control mode)")


#: The methods tetherd adds under --sim (the service's routes, the protocol reference).
SIM_METHODS = {
    "sim.inject": MethodSpec(InjectParams, InjectResult, "control", "make a simulated device show a fault (--sim)"),
    "sim.faults": MethodSpec(NoParams, FaultsResult, "read", "the faults each simulated transport can show (--sim)"),
    "sim.state": MethodSpec(NoParams, SimStateResult, "read", "what the simulated devices show now: a true cable "
                            "machine's effector position, each ODrive node's or relay slot's mode (--sim)"),
}
