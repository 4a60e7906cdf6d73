"""The servo_serial transport against each protocol's simulator on a pty: all 12 servos follow, feedback is
what the README says it is, and every fault ends the link with the reason."""

from __future__ import annotations

import asyncio
import os
import re
from pathlib import Path

import numpy as np
import pytest

from tests.e2e_util import run
from tests.servo_util import EXAMPLES, PROTOCOLS, drive, rig, sine, spider_axes
from tether.daemon.settings import load_settings
from tether.daemon.transports.base import LinkState, TransportError
from tether.daemon.transports.servo.options import ServoSerialOptions
from tether.daemon.transports.servo_serial import ServoSerialTransport


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_all_twelve_servos_follow_and_feedback_tracks(protocol: str, tmp_path: Path) -> None:
    async def body() -> None:
        async with rig(protocol, tmp_path / "tty") as (sim, transport):
            await drive(transport, sine(), 1.25)  # ends at the sine's peak, +0.3 rad
            await asyncio.sleep(0.15)  # the servos settle on the last setpoint
            assert transport.state is LinkState.ACTIVE, transport.reason
            position, velocity = transport.feedback()
            assert position == pytest.approx(np.full(12, 0.3), abs=0.02)
            assert np.all(np.isfinite(velocity))
            axes, _ = spider_axes(protocol)
            if protocol == "dynamixel":  # measured: where the simulated servos really are
                assert sim.present_rad() == pytest.approx(np.full(12, 0.3), abs=0.01)  # type: ignore[attr-defined]
            else:  # the pulses on each channel, through the mapping's own numbers (mirrored legs included)
                expected = [transport.map.channels[i].neutral + transport.map.gain[i] * 0.3 for i in range(12)]
                channels = [a.address for a in axes]
                assert sim.output_us[channels] == pytest.approx(expected, abs=1.0)  # type: ignore[attr-defined]
                assert sim.protocol_errors == 0

    run(body())


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_pty_closed_mid_motion_is_a_fault_and_recover_needs_the_device_back(protocol: str, tmp_path: Path) -> None:
    async def body() -> None:
        async with rig(protocol, tmp_path / "tty") as (sim, transport):
            await drive(transport, sine(), 0.2)
            sim.port.vanish()
            await drive(transport, sine(), 0.5, until=lambda: transport.state is LinkState.FAULTED)
            assert transport.state is LinkState.FAULTED
            assert "vanished" in (transport.reason or "") or "no reply" in (transport.reason or "")
            with pytest.raises(TransportError, match="cannot open"):
                await transport.recover()
            sim.port.replug()
            await transport.recover()
            assert transport.state is LinkState.ACTIVE
            await drive(transport, sine(), 0.2)
            assert transport.state is LinkState.ACTIVE, transport.reason

    run(body())


@pytest.mark.parametrize(("protocol", "match"), [
    ("ssc32", "reads .* us, but .* was commanded"),
    ("maestro", "reads .* us, but .* was commanded|reply garbled on the line"),
    ("dynamixel", "garbled bytes on the Dynamixel bus"),
])
def test_replies_garbled_on_the_wire_are_a_fault(protocol: str, match: str, tmp_path: Path) -> None:
    async def body() -> None:
        async with rig(protocol, tmp_path / "tty") as (sim, transport):
            await drive(transport, sine(), 0.2)
            sim.port.garble(to_host=6)
            await drive(transport, sine(), 1.0, until=lambda: transport.state is LinkState.FAULTED)
            assert transport.state is LinkState.FAULTED
            assert transport.reason is not None
            assert re.search(match, transport.reason), transport.reason

    run(body())


@pytest.mark.parametrize(("protocol", "count", "after", "tick_s", "match"), [
    # No checksum: one digit of the first pulse flips (1500 -> 1100) and the line still parses. With a query
    # after every line (20 Hz ticks, 20 Hz polls) the read-back catches the pulse that nobody commanded.
    ("ssc32", 1, 4, 0.05, "channel 0 \\(leg1.coxa\\) reads .* us, but .* was commanded"),
    ("maestro", 1, 0, 0.004, "Maestro reports serial protocol error"),
    ("dynamixel", 400, 0, 0.004, "no reply from Dynamixel id"),  # servos drop the packets they cannot check
])
def test_commands_garbled_on_the_way_to_the_device_are_a_fault(protocol: str, count: int, after: int,
                                                               tick_s: float, match: str, tmp_path: Path) -> None:
    async def body() -> None:
        async with rig(protocol, tmp_path / "tty") as (sim, transport):
            await drive(transport, sine(), 0.2, dt_s=tick_s)
            sim.port.garble(to_device=count, after=after)
            await drive(transport, sine(), 1.5, dt_s=tick_s, until=lambda: transport.state is LinkState.FAULTED)
            assert transport.state is LinkState.FAULTED
            assert re.search(match, transport.reason or ""), transport.reason

    run(body())


def test_a_dynamixel_hardware_error_names_the_servo_and_its_axis(tmp_path: Path) -> None:
    async def body() -> None:
        async with rig("dynamixel", tmp_path / "tty") as (sim, transport):
            await drive(transport, sine(), 0.2)
            sim.fail(5)  # type: ignore[attr-defined]  # overload, the simulator's default
            await drive(transport, sine(), 0.5, until=lambda: transport.state is LinkState.FAULTED)
            assert transport.reason == ("servos: Dynamixel id 5 (leg2.femur): hardware error: overload "
                                        "(Hardware Error Status 0x20)")

    run(body())


def test_a_dynamixel_that_stops_following_is_a_fault(tmp_path: Path) -> None:
    async def body() -> None:
        async with rig("dynamixel", tmp_path / "tty") as (sim, transport):
            await drive(transport, sine(), 0.2)
            sim.torque[3] = False  # type: ignore[attr-defined]  # the servo goes limp but keeps answering
            # Everything ramps down at 1 rad/s; the limp servo stays behind.
            await drive(transport, lambda t: np.full(12, 0.2 - t), 0.8,
                        until=lambda: transport.state is LinkState.FAULTED)
            assert "leg2.coxa (Dynamixel id 4)" in (transport.reason or ""), transport.reason
            assert "from its setpoint" in (transport.reason or "")

    run(body())


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_estop_cuts_every_servo(protocol: str, tmp_path: Path) -> None:
    async def body() -> None:
        async with rig(protocol, tmp_path / "tty") as (sim, transport):
            await drive(transport, sine(), 0.2)
            transport.estop()
            await drive(transport, sine(), 0.1)  # writes after an e-stop send nothing
            await asyncio.sleep(0.05)
            if protocol == "dynamixel":
                assert not sim.torque.any()  # type: ignore[attr-defined]
            else:
                assert not sim.output_us.any()  # type: ignore[attr-defined]
            await transport.recover()
            await drive(transport, sine(), 0.2)
            if protocol == "dynamixel":
                assert sim.torque.all()  # type: ignore[attr-defined]
            else:
                assert sim.output_us[[a.address for a in transport.axes]].all()  # type: ignore[attr-defined]

    run(body())


def test_open_fails_naming_the_port_when_nothing_answers_or_nothing_is_there(tmp_path: Path) -> None:
    async def body() -> None:
        axes, base = spider_axes("maestro")
        master, slave = os.openpty()
        try:
            silent = ServoSerialOptions.model_validate({**base, "port": os.ttyname(slave), "open_timeout_s": 0.2})
            with pytest.raises(TransportError, match=r"no reply from the Maestro .* within 0.2 s"):
                await ServoSerialTransport("servos", silent, axes).open()
        finally:
            os.close(master)
            os.close(slave)
        missing = ServoSerialOptions.model_validate({**base, "port": str(tmp_path / "nothing")})
        with pytest.raises(TransportError, match=r"cannot open .*nothing"):
            await ServoSerialTransport("servos", missing, axes).open()

    run(body())


def test_a_restarted_daemon_starts_from_the_pulses_the_controller_still_sends(tmp_path: Path) -> None:
    async def body() -> None:
        async with rig("maestro", tmp_path / "tty") as (_sim, transport):
            await drive(transport, lambda t: np.full(12, 0.25), 0.3)
            await transport._disconnect(release=False)  # the daemon goes; the controller keeps its pulses
            await transport.open()
            assert transport.feedback()[0] == pytest.approx(np.full(12, 0.25), abs=0.002)

    run(body())


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_feedback_velocity_follows_a_ramp(protocol: str, tmp_path: Path) -> None:
    async def body() -> None:
        async with rig(protocol, tmp_path / "tty") as (_sim, transport):
            await drive(transport, lambda t: np.full(12, -0.3), 0.3)  # there first, then 1 rad/s (inside 5.2)
            readings: list[np.ndarray] = []

            def read() -> bool:
                readings.append(transport.feedback()[1].copy())
                return False

            await drive(transport, lambda t: np.full(12, -0.3 + 1.0 * t), 0.5, until=read)
            position, _ = transport.feedback()
            # The median over the ramp's last 0.1 s of ticks: a stall of this process (the simulated servos run in
            # it) bunches a few writes, and the servo measures the bunch, not the ramp.
            velocity = np.median(readings[-25:], axis=0)
            assert velocity == pytest.approx(np.ones(12), abs=0.25)
            assert position == pytest.approx(np.full(12, 0.2), abs=0.1)

    run(body())


def test_the_simulator_hook_gives_options_that_reach_the_simulated_device() -> None:
    async def body() -> None:
        axes, base = spider_axes("dynamixel")
        options = ServoSerialOptions.model_validate(base)
        sim = ServoSerialTransport.simulator("servos", options, axes)
        assert sim is not None
        reached = await sim.start()
        try:
            assert isinstance(reached, ServoSerialOptions) and reached.root.port.startswith("/dev/pts/")
            assert reached.root.model_copy(update={"port": base["port"]}) == options.root  # only the port differs
            transport = ServoSerialTransport("servos", reached, axes)
            await transport.open()
            assert transport.state is LinkState.ACTIVE
            await transport.close()
        finally:
            await sim.stop()

    run(body())


def test_a_line_too_slow_for_the_loop_rate_is_a_fault_naming_the_baud(tmp_path: Path) -> None:
    async def body() -> None:
        async with rig("ssc32", tmp_path / "tty", timeout_s=5.0) as (sim, transport):
            assert sim.port.loop is not None and sim.port.master is not None
            sim.port.loop.remove_reader(sim.port.master)  # the device stops taking bytes: the pty fills up
            await drive(transport, sine(), 3.0, until=lambda: transport.state is LinkState.FAULTED)
            assert re.search(r"bytes waiting to go out to .*: 115200 baud cannot carry this loop rate",
                             transport.reason or ""), transport.reason

    run(body())


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_the_examples_share_the_spiders_joints(protocol: str) -> None:
    spider = load_settings(EXAMPLES / "spider.toml")
    example = load_settings(EXAMPLES / f"spider-{protocol}.toml")
    assert list(example.axes) == list(spider.axes)
    for name, axis in example.axes.items():
        # The same joints and limits; the home may differ (the gait planner's rest pose, the rigs' neutral).
        assert axis.limits()._replace(home=0.0) == spider.axes[name].limits()._replace(home=0.0), name
    assert example.transports["servos"].kind == "servo_serial"
