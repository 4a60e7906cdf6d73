"""``tetherd --sim``: every transport whose class has a protocol-level simulator (``Transport.simulator``) is
driven through it, so its real encoders and decoders run against simulated devices; every other transport is
replaced by the ``sim`` transport. Simulators run inside the daemon, survive reloads that leave their transport
and axes alone, and stop when the daemon does. ``sim.inject`` makes one show a fault.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field

from pydantic import BaseModel, ConfigDict, Field

from tether.daemon.plugins import transport_class
from tether.daemon.settings import Settings, SettingsError, TransportSection, simulated
from tether.daemon.transports.base import Simulator, bound_axes

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Running:
    key: str  # what the simulator was built from: the transport's section and its axes
    simulator: Simulator
    section: TransportSection  # the transport, pointed at the simulator


@dataclass
class Prepared:
    settings: Settings  # what the daemon runs: simulated transports point at their simulators
    running: dict[str, Running]
    started: list[Simulator] = field(default_factory=list)  # new in this preparation


class SimulatorHost:
    def __init__(self) -> None:
        self.running: dict[str, Running] = {}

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
                          [[a.name, a.address, a.settings.model_dump(mode="json")] for a in axes]], sort_keys=True)
        current = self.running.get(name)
        if current is not None and current.key == key:
            prepared.running[name] = current
            return
        simulator = (cls.simulator(name, cls.Options.model_validate(section.options), axes, settings)
                     if axes else None)
        if simulator is None:
            return
        options = await simulator.start()
        prepared.started.append(simulator)
        prepared.running[name] = Running(key, simulator, TransportSection(kind=section.kind,
                                                                          options=options.model_dump(mode="json")))

    async def commit(self, prepared: Prepared) -> None:
        """The daemon now runs ``prepared.settings``: stop the simulators it no longer uses."""
        kept = {id(r.simulator) for r in prepared.running.values()}
        old, self.running = self.running, prepared.running
        for running in old.values():
            if id(running.simulator) not in kept:
                await _stop(running.simulator)

    async def discard(self, prepared: Prepared) -> None:
        for simulator in prepared.started:
            await _stop(simulator)
        prepared.started = []

    async def stop(self) -> None:
        for running in self.running.values():
            await _stop(running.simulator)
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


async def _stop(simulator: Simulator) -> None:
    try:
        await simulator.stop()
    except Exception:
        log.exception("stopping simulator %s", type(simulator).__name__)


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
