"""The arduino_uart transport against the relay simulator on a pty: start-up, setpoints reaching the simulated
ODrive boards as ASCII, feedback in axis units, e-stop, every fault with its reason, recovery, the wire budget."""

from __future__ import annotations

import asyncio
import os
import re
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import pytest

from tests.e2e_util import StartDaemon
from tests.machine_util import EXAMPLES
from tether.daemon.settings import LinearAxis, load_settings
from tether.daemon.sim.relay import RelayCore
from tether.daemon.sim.relay_sim import RelaySimulator
from tether.daemon.transports import relay_protocol as rp
from tether.daemon.transports.arduino_uart import RETRY_S, ArduinoUartOptions, ArduinoUartTransport
from tether.daemon.transports.base import AxisBinding, LinkState, TransportError, bound_axes
from tether.protocol.client import Client

TURNS_PER_MM = 0.0079577


def cables(n: int = 9, **kw: Any) -> list[AxisBinding]:
    axis = LinearAxis(min_mm=300, max_mm=4800, home_mm=1800, max_speed_mm_s=400, max_accel_mm_s2=3000,
                      turns_per_mm=TURNS_PER_MM, turns_at_zero=-5.0, **kw)
    return [AxisBinding(f"cable{i + 1}", i, axis) for i in range(n)]


Body = Callable[[ArduinoUartTransport, RelaySimulator], Awaitable[None]]


def with_relay(body: Body, axes: list[AxisBinding] | None = None, **options: Any) -> None:
    axes = axes or cables()

    async def main() -> None:
        sim = ArduinoUartTransport.simulator("winches", ArduinoUartOptions(port="unused", **options), axes)
        assert isinstance(sim, RelaySimulator)  # the hook tetherd --sim uses; start() gives the pty's options
        transport = ArduinoUartTransport("winches", await sim.start(), axes)
        try:
            await transport.open()
            await body(transport, sim)
        finally:
            await transport.close()
            await sim.stop()

    asyncio.run(asyncio.wait_for(main(), 30))


async def run_ticks(transport: ArduinoUartTransport, position: np.ndarray, ticks: int, dt: float = 0.004) -> None:
    for _ in range(ticks):
        transport.write(position, np.zeros_like(position), dt)
        await asyncio.sleep(dt)


async def until_faulted(transport: ArduinoUartTransport, position: np.ndarray, timeout: float = 5.0) -> str:
    deadline = time.monotonic() + timeout
    while transport.state is not LinkState.FAULTED:
        assert time.monotonic() < deadline, "the transport never faulted"
        await run_ticks(transport, position, 1)
    assert transport.reason is not None
    return transport.reason


def test_start_up_arms_every_axis_from_where_it_is() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        assert t.state is LinkState.ACTIVE
        np.testing.assert_allclose(t.feedback()[0], 1800.0, atol=1e-3)  # the boards' positions, read at start
        assert [b.closed_loop for b in sim.boards] == [[True, True]] * 4 + [[True, False]]
        assert sim.core.watchdog_ms == 500

    with_relay(body)


def test_setpoints_move_the_boards_and_feedback_comes_back_in_mm() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        target = 1800.0 + np.arange(9) * 2.0
        await run_ticks(t, target, 100)
        turns = np.concatenate([b.motors.position for b in sim.boards])[:9]
        np.testing.assert_allclose(turns, -5.0 + TURNS_PER_MM * target, atol=2e-4)  # 1e-4 turn = 12.6 um
        np.testing.assert_allclose(t.feedback()[0], target, atol=0.03)
        assert sim.frames_sent > 100 and t.crc_errors == t.lost_frames == 0

    with_relay(body)


def test_estop_idles_the_motors_and_recover_arms_them_again() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        t.estop()
        await asyncio.sleep(0.05)
        assert not any(m for b in sim.boards for m in b.closed_loop)
        await t.recover()
        assert t.state is LinkState.ACTIVE and sim.boards[0].closed_loop == [True, True]

    with_relay(body)


def test_a_host_that_goes_silent_gets_every_motor_idled() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        await run_ticks(t, np.full(9, 1800.0), 5)
        assert t._monitor is not None
        t._monitor.cancel()  # a hung host: no setpoints, no heartbeats
        await asyncio.sleep(0.3)
        assert all(b.closed_loop[0] for b in sim.boards), "idled before the 500 ms watchdog"
        await asyncio.sleep(0.4)
        assert not any(m for b in sim.boards for m in b.closed_loop)
        assert sim.core.tripped
        assert "watchdog fired" in (t.reason or "")  # and the host hears why, once it listens again

    with_relay(body)


async def until(what: str, done: Callable[[], bool], transport: ArduinoUartTransport, position: np.ndarray,
                timeout: float = 3.0) -> None:
    """Tick setpoints at ``position`` (the machine does so while tensioned: they follow the encoders) until done."""
    deadline = time.monotonic() + timeout
    while not done():
        assert time.monotonic() < deadline, f"not within {timeout} s: {what} ({transport.reason})"
        await run_ticks(transport, position, 1)


def modes(sim: RelaySimulator) -> set[str]:
    return {f"{d['state']}/{d['control_mode']}" for d in sim.state()["slots"].values()}


def test_torque_mode_pulls_with_the_reel_in_torque_and_setpoints_meanwhile_reach_no_board() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        at = t.feedback()[0].copy()
        t.hold_tension(np.full(9, 10.0))
        await until("torque mode", lambda: modes(sim) == {"CLOSED_LOOP_CONTROL/torque"}, t, at)
        # 10 N on a 40 mm drum, against the way the cable pays out: c <motor> -0.2000 on every board.
        np.testing.assert_allclose(np.concatenate([b.torque_nm for b in sim.boards])[:9], -0.2, atol=5e-5)
        await run_ticks(t, at + 50.0, 50)  # setpoints that would move 50 mm: no `p` line ends torque mode
        assert modes(sim) == {"CLOSED_LOOP_CONTROL/torque"}
        np.testing.assert_allclose(t.feedback()[0], at, atol=1e-6)  # no true machine: the winches just hold
        t.hold_position(at + 1.0)
        await until("position control", lambda: modes(sim) == {"CLOSED_LOOP_CONTROL/position"}, t, at + 1.0)
        await until("held where HOLD said", lambda: bool(np.allclose(t.feedback()[0], at + 1.0, atol=0.007)), t,
                    at + 1.0)
        assert [b.torque_nm.tolist() for b in sim.boards[:4]] == [[0.0, 0.0]] * 4  # no torque feed-forward left
        assert t.state is LinkState.ACTIVE and t._mode_change is not None and t._mode_change.done()

    with_relay(body)


def test_a_relay_that_does_not_acknowledge_torque_mode_faults_the_link() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        at = t.feedback()[0].copy()
        sim.mute(rp.FrameType.ACK)
        started = time.monotonic()
        t.hold_tension(np.full(9, 10.0))
        reason = await until_faulted(t, at)
        assert reason == f"winches: the relay on {t.opts.port} did not acknowledge torque mode within 0.6 s"
        assert time.monotonic() - started >= 0.6  # not before: asked again every 0.25 s meanwhile
        assert modes(sim) == {"CLOSED_LOOP_CONTROL/torque"}  # it did get there: what the link lost was the ACK

    with_relay(body, open_timeout_s=0.6)


def test_an_estop_while_torque_mode_is_unacknowledged_asks_for_it_no_more() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        sim.mute(rp.FrameType.ACK)
        t.hold_tension(np.full(9, 10.0))
        t.estop()
        end = time.monotonic() + 3 * RETRY_S  # what the transport would have asked again in that time
        while time.monotonic() < end:
            await asyncio.sleep(0.01)
            assert sim.core.torque == 0 and modes(sim) == {"IDLE/torque"}, "TORQUE was sent again after the e-stop"

    with_relay(body)


def test_close_leaves_the_motors_idle() -> None:
    async def main() -> None:
        axes = cables(2)
        sim = RelaySimulator(ArduinoUartOptions(port="unused"), axes)
        t = ArduinoUartTransport("w", await sim.start(), axes)
        await t.open()
        await t.close()
        await asyncio.sleep(0.05)
        assert sim.boards[0].closed_loop == [False, False]
        await sim.stop()

    asyncio.run(main())


def test_the_port_vanishing_is_a_fault_and_recover_comes_back() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        here = np.full(9, 1800.0)
        await run_ticks(t, here, 10)
        sim.vanish()
        reason = await until_faulted(t, here)
        assert "the relay's port" in reason and "went away" in reason and str(sim.path) in reason
        sim.reappear()
        await t.recover()
        assert t.state is LinkState.ACTIVE
        await run_ticks(t, here, 10)
        assert t.state is LinkState.ACTIVE

    with_relay(body)


def test_silent_relay_heartbeat_is_a_fault() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        sim.mute(rp.FrameType.HEARTBEAT)
        reason = await until_faulted(t, np.full(9, 1800.0))
        assert "no heartbeat from the relay" in reason and "limit 0.5 s" in reason

    with_relay(body)


def test_garbled_bytes_beyond_the_threshold_are_a_fault() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        sim.garble_fraction = 0.02  # about 5 bad frames a second at 250 Hz: tolerated
        await run_ticks(t, np.full(9, 1800.0), 150)
        assert t.state is LinkState.ACTIVE and t.crc_errors > 0
        sim.garble_fraction = 0.3
        reason = await until_faulted(t, np.full(9, 1800.0))
        assert "bad or lost frames" in reason and "CRC errors" in reason
        sim.garble_fraction = 0.0
        await t.recover()  # the port still works: re-armed in place, never idle (idle drops a cable machine's load)
        assert t.state is LinkState.ACTIVE and t.crc_errors == 0
        assert sum(b.idle_requests for b in sim.boards) == 0
        assert all(b.closed_loop[0] for b in sim.boards)

    with_relay(body)


def test_garbled_bytes_towards_the_relay_are_counted_from_its_heartbeats() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        sim.garble_host_fraction = 0.3
        reason = await until_faulted(t, np.full(9, 1800.0))
        assert t.crc_errors == 0 and t.lost_frames == 0  # nothing wrong on the way back
        assert re.search(r"0 CRC errors, 0 lost frames from the relay, [1-9]\d* bad or lost frames at the relay",
                         reason), reason

    with_relay(body)


def test_ten_percent_of_frames_lost_is_a_fault() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        sim.drop_fraction = 0.1
        reason = await until_faulted(t, np.full(9, 1800.0))
        assert "lost frames" in reason and t.lost_frames > 10

    with_relay(body)


def test_a_relay_error_frame_names_board_motor_and_axis() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        sim.boards[3].receive = lambda data, now: b""  # type: ignore[method-assign]  # board 3 stops answering
        reason = await until_faulted(t, np.full(9, 1800.0))
        assert reason.startswith("winches: relay: board 3 motor ")
        assert "(axis cable7)" in reason or "(axis cable8)" in reason
        assert "did not answer the feedback poll" in reason

    with_relay(body)


def test_feedback_that_stops_while_setpoints_flow_is_a_fault() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        await run_ticks(t, np.full(2, 1800.0), 5)
        sim.mute(rp.FrameType.FEEDBACK)
        reason = await until_faulted(t, np.full(2, 1800.0))
        assert "no feedback from the relay" in reason

    with_relay(body, axes=cables(2))


def test_a_relay_that_resets_is_a_fault() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        await run_ticks(t, np.full(9, 1800.0), 5)
        # Rebooted: nothing armed, no error frame, and (by chance) its numbering goes on, so only the
        # heartbeat's flags can tell.
        seq, sim.core = sim.core.seq, RelayCore(len(sim.boards))
        sim.core.seq = seq
        reason = await until_faulted(t, np.full(9, 1800.0))
        assert "reports its motors not armed (did it reset?)" in reason

    with_relay(body)


def test_start_up_repeats_config_until_a_booting_relay_answers() -> None:
    async def body(t: ArduinoUartTransport, sim: RelaySimulator) -> None:
        await t.close()
        sim.deaf_until = time.monotonic() + 0.6  # a MEGA in its bootloader drops what it hears
        await t.open()
        assert t.state is LinkState.ACTIVE

    with_relay(body)


def test_a_port_that_does_not_exist_is_named() -> None:
    t = ArduinoUartTransport("winches", ArduinoUartOptions(port="/dev/no-such-relay"), cables(2))
    with pytest.raises(TransportError, match="cannot open the relay's port /dev/no-such-relay"):
        asyncio.run(t.open())
    assert t.state is LinkState.CLOSED


def test_a_silent_device_is_not_taken_for_a_relay() -> None:
    master, slave = os.openpty()
    try:
        t = ArduinoUartTransport("winches", ArduinoUartOptions(port=os.ttyname(slave), open_timeout_s=0.2), cables(2))
        with pytest.raises(TransportError, match=r"did not acknowledge CONFIG within 0\.2 s"):
            asyncio.run(t.open())
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize(("addresses", "message"), [
    ([0, 10], "axis cable2 has address 10; an arduino_uart address is a relay slot 0..9"),
    ([0, "1"], "axis cable2 has address '1'"), ([3, 3], "axes cable1 and cable2 share relay slot 3")])
def test_bad_addresses_name_the_axis(addresses: list[Any], message: str) -> None:
    axes = [AxisBinding(f"cable{i + 1}", a, cables(1)[0].settings) for i, a in enumerate(addresses)]
    with pytest.raises(TransportError, match=message):
        ArduinoUartTransport("winches", ArduinoUartOptions(port="x"), axes)


def test_heartbeat_must_feed_the_watchdog() -> None:
    with pytest.raises(ValueError, match="at most half of watchdog_ms"):
        ArduinoUartOptions(port="x", watchdog_ms=50, heartbeat_s=0.05)


def test_wire_budget_of_the_thesis_printer() -> None:
    """printer9: 80-byte setpoint frames at 1 Mbaud, but each board's UART at 115200 carries two `p` lines and
    one `f` poll a tick (19 + 19 + 4 bytes at the longest cable and speed): 11520 / 42 = 274 Hz."""
    settings = load_settings(EXAMPLES / "printer9.toml")
    axes = [binding for _, binding in bound_axes(settings.axes, "winches")]
    transport = ArduinoUartTransport("winches", ArduinoUartOptions(port="x"), axes)
    budget = transport.wire_budget()
    assert budget.max_rate_hz == pytest.approx(11520 / 42)
    assert budget.max_rate_hz >= settings.loop.rate_hz
    assert "host -> relay at 1000000 baud: 80 B/tick -> 1248 Hz" in budget.detail
    assert "Limit: board 0 at 115200 baud" in budget.detail
    slow = ArduinoUartTransport("w", ArduinoUartOptions(port="x", board_baud=[115200] * 4 + [19200]), axes)
    assert slow.wire_budget().max_rate_hz == pytest.approx(1920 / 23)  # board 4: one p line and a poll
    assert "Limit: board 4 at 19200 baud" in slow.wire_budget().detail


@pytest.mark.slow
def test_tetherd_refuses_to_start_naming_a_wrong_relay_slot(tetherd: StartDaemon) -> None:
    text = (EXAMPLES / "printer9.toml").read_text().replace("address = 8\n", "address = 12\n")
    daemon = tetherd(config_text=text, sim=False, wait=False)
    daemon.exit_expected = True
    assert daemon.wait_exit(15) == 1
    message = r"cannot start: winches: axis cable9 has address 12; an arduino_uart address is a relay slot 0\.\.9"
    assert daemon.wait_for_log(message), daemon.stderr_tail()
    assert "Traceback" not in daemon.stderr()


@pytest.mark.slow
def test_a_missing_relay_port_leaves_tetherd_up_in_fault_naming_it(tetherd: StartDaemon) -> None:
    """The relay not plugged in yet: tetherd starts in fault with the reason, and `clear` tries again."""
    text = (EXAMPLES / "printer9.toml").read_text().replace('port = "/dev/ttyACM0"', 'port = "/dev/no-such-relay"')
    daemon = tetherd(config_text=text, sim=False)
    assert daemon.wait_for_log("cannot open the relay's port /dev/no-such-relay"), daemon.stderr_tail()

    async def status() -> dict[str, Any]:
        async with await Client.connect(daemon.socket_path) as client:
            return await client.call("status")

    st = asyncio.run(status())
    assert st["state"] == "fault" and "/dev/no-such-relay" in st["reason"]
    assert "Traceback" not in daemon.stderr()
