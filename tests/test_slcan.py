"""The SLCAN bridge (how tetherd's transports reach the simulator process's virtual CAN bus, as they would a
CANable): frames cross it unchanged both ways, decoded by python-can's own slcan bus (and tether's faster reader);
the adapter answers commands as a CANable does; a host that does not read loses whole frames, never half a line."""

from __future__ import annotations

import asyncio
import itertools
import os
import termios
import threading
import time
import tty
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tether.daemon.sim.slcan import OK, REFUSED, SERIAL_NUMBER, VERSION, SlcanAdapter, SlcanBridge
from tether.daemon.transports.odrive_can import _Notifier
from tether.daemon.transports.slcan import MAX_WAITING_BYTES, SlcanBus

BITRATE = 1_000_000
_channels = itertools.count(1)


@contextmanager
def bridge_served(bitrate: int = BITRATE) -> Iterator[tuple[SlcanBridge, can.BusABC]]:
    """A bridge on its own event loop in a thread (as in the simulator process), and a device on its bus."""
    channel = f"test-slcan-{next(_channels)}"
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    bridge = SlcanBridge(channel, bitrate)
    device = can.Bus(interface="virtual", channel=channel)
    try:
        asyncio.run_coroutine_threadsafe(bridge.start(), loop).result(5.0)
        yield bridge, device
    finally:
        device.shutdown()
        asyncio.run_coroutine_threadsafe(bridge.stop(), loop).result(5.0)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5.0)
        loop.close()


def python_can_slcan(path: str, bitrate: int = BITRATE) -> can.BusABC:
    return can.Bus(interface="slcan", channel=path, bitrate=bitrate, sleep_after_open=0.0)


def tether_slcan(path: str, bitrate: int = BITRATE) -> can.BusABC:
    return SlcanBus(path, bitrate=bitrate, sleep_after_open=0.0)


HOSTS = {"python-can slcan": python_can_slcan, "tether SlcanBus": tether_slcan}


def fields(msg: can.Message) -> tuple[object, ...]:
    return msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc, bytes(msg.data)


@st.composite
def frames(draw: st.DrawFn) -> can.Message:
    extended, remote = draw(st.booleans()), draw(st.booleans())
    ident = draw(st.integers(0, 0x1FFFFFFF if extended else 0x7FF))
    dlc = draw(st.integers(0, 8))
    data = b"" if remote else draw(st.binary(min_size=dlc, max_size=dlc))
    return can.Message(arbitration_id=ident, is_extended_id=extended, is_remote_frame=remote, dlc=dlc, data=data)


@pytest.mark.parametrize("open_host", HOSTS.values(), ids=HOSTS.keys())
def test_frames_cross_the_bridge_unchanged_both_ways(open_host: Callable[[str], can.BusABC]) -> None:
    with bridge_served() as (bridge, device):
        host = open_host(bridge.port.path)
        try:
            @settings(max_examples=60, deadline=None)
            @given(st.lists(frames(), min_size=1, max_size=8))
            def round_trip(batch: list[can.Message]) -> None:
                for frame in batch:
                    host.send(frame)
                    sent = device.recv(2.0)
                    assert sent is not None and fields(sent) == fields(frame)
                    device.send(frame)
                    received = host.recv(2.0)
                    assert received is not None and fields(received) == fields(frame)

            round_trip()
        finally:
            host.shutdown()


def test_nothing_passes_at_another_bitrate() -> None:
    frame = can.Message(arbitration_id=0x009, data=bytes(8), is_extended_id=False)
    with bridge_served() as (bridge, device):
        host = python_can_slcan(bridge.port.path, bitrate=500_000)
        host.send(frame)
        device.send(frame)
        assert device.recv(0.3) is None and host.recv(0.3) is None
        host.shutdown()
        host = python_can_slcan(bridge.port.path)  # the same adapter at the bus's bitrate: frames pass
        host.send(frame)
        assert device.recv(2.0) is not None
        host.shutdown()


def test_python_can_reads_the_version_and_serial_number() -> None:
    with bridge_served() as (bridge, _):
        host = can.Bus(interface="slcan", channel=bridge.port.path, bitrate=BITRATE, sleep_after_open=0.0)
        assert host.get_version(2.0) == (10, 10)
        assert host.get_serial_number(2.0) == "TSIM"
        host.shutdown()


#: A session with the adapter: (what the host sends, the reply, the frame it puts on the bus or None).
SESSION = [
    ("O", REFUSED, None),  # no bitrate yet: the channel cannot open
    ("t1230", REFUSED, None),  # closed: nothing is sent
    ("S9", OK, None),
    ("S8", OK, None),
    ("O", OK, None),
    ("S6", REFUSED, None),  # the bitrate changes only while closed
    ("t1232A0B1", OK, can.Message(arbitration_id=0x123, data=b"\xa0\xb1", is_extended_id=False)),
    ("T1FFFFFFF0", OK, can.Message(arbitration_id=0x1FFFFFFF, data=b"", is_extended_id=True)),
    ("r0098", OK, can.Message(arbitration_id=0x009, dlc=8, is_remote_frame=True, is_extended_id=False)),
    ("t8000", REFUSED, None),  # an 11-bit id above 0x7FF
    ("T200000000", REFUSED, None),  # a 29-bit id above 0x1FFFFFFF
    ("t1239", REFUSED, None),  # a length above 8
    ("t12320A", REFUSED, None),  # fewer data digits than the length says
    ("t1231zz", REFUSED, None),  # not hex
    ("r12310", REFUSED, None),  # a remote frame carries no data
    ("d1231AA", REFUSED, None),  # CAN FD: not this adapter
    ("Z1", REFUSED, None),  # time stamps: not this adapter
    ("V", VERSION, None),
    ("N", SERIAL_NUMBER, None),
    ("", OK, None),
    ("C", OK, None),
    ("L", OK, None),
    ("t1230", REFUSED, None),  # listen only: receives, sends nothing
]


def test_the_adapter_answers_each_command_as_a_canable() -> None:
    adapter = SlcanAdapter(BITRATE)
    for command, reply, frame in SESSION:
        sent, answer = adapter.from_host(command.encode("ascii") + b"\r", 1.0)
        assert answer == reply, command
        assert [fields(f) for f in sent] == ([fields(frame)] if frame is not None else []), command
    assert adapter.mode == "listen" and adapter.passing  # listening at the bus's bitrate: frames reach the host
    assert adapter.to_host(can.Message(arbitration_id=0x10, data=b"\x01", is_extended_id=False)) == b"t010101\r"


def test_a_command_split_across_reads_and_noise_without_an_end() -> None:
    adapter = SlcanAdapter(BITRATE)
    assert adapter.from_host(b"S8\rO\rt12", 1.0) == ([], OK + OK)
    sent, reply = adapter.from_host(b"31FF\r", 2.0)
    assert reply == OK and [(f.arbitration_id, bytes(f.data), f.timestamp) for f in sent] == [(0x123, b"\xff", 2.0)]
    assert adapter.from_host(b"x" * 40, 3.0) == ([], REFUSED)  # no command is that long: dropped
    assert adapter.from_host(b"t0010\r", 4.0)[1] == OK  # and the next one is understood


def test_a_host_that_does_not_read_loses_whole_frames_newest_first() -> None:
    sent = 5000  # about 110 kB of lines: more than the pty and the adapter's buffer hold
    with bridge_served() as (bridge, device):
        host = python_can_slcan(bridge.port.path)
        deadline = time.monotonic() + 10.0
        while not bridge.adapter.passing:  # the adapter reads the host's open on its own loop
            assert time.monotonic() < deadline, "the adapter did not open"
            time.sleep(0.01)
        for k in range(sent):
            device.send(can.Message(arbitration_id=k % 0x800, data=k.to_bytes(4, "big"), is_extended_id=False))
        while bridge.frames_to_host + bridge.frames_dropped < sent:
            assert time.monotonic() < deadline, "the bridge did not take every frame from the bus"
            time.sleep(0.01)
        received = []
        while (msg := host.recv(0.5)) is not None:
            received.append(int.from_bytes(msg.data, "big"))
        host.shutdown()
    assert bridge.frames_dropped > 0
    # the oldest arrive, in order, each whole (python-can would fail on a cut line); the rest were dropped
    assert received == list(range(sent - bridge.frames_dropped))


def test_an_adapter_that_stops_reading_fails_sends_and_never_holds_them_up() -> None:
    """A hung adapter (or a stopped simulator process) must not stall the host: python-can's own send would wait
    for ever once the port is full; tether's fails, and sends again once the adapter reads."""
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)
    os.set_blocking(master, False)
    host = SlcanBus(os.ttyname(slave), bitrate=BITRATE, sleep_after_open=0.0)
    frame = can.Message(arbitration_id=0x00C, data=bytes(range(8)), is_extended_id=False)
    outcome: list[str] = []

    def send_many() -> None:  # about 110 kB of lines: far more than the pty holds
        for _ in range(5000):
            try:
                host.send(frame)
                outcome.append("sent")
            except can.CanOperationError as exc:
                outcome.append(str(exc))

    sender = threading.Thread(target=send_many, daemon=True)
    sender.start()
    sender.join(60.0)
    try:
        assert not sender.is_alive(), "a send waited for the adapter"
        refused = [o for o in outcome if o != "sent"]
        assert refused and all(o.startswith("the adapter takes nothing") for o in refused)

        def drain() -> bytes:
            data = b""
            while True:
                try:
                    data += os.read(master, 65536)
                except BlockingIOError:
                    return data

        wire = drain()
        host.send(frame)  # the adapter reads again: what waited goes first, then this frame
        wire += drain()
        lines = wire.split(b"\r")
        assert lines[-1] == b"" and set(lines[:5]) <= {b"C", b"S8", b"", b"O"}
        assert lines[5:-1] == [b"t00C80001020304050607"] * (outcome.count("sent") + 1)  # each whole, none lost
        assert len(wire) > MAX_WAITING_BYTES
    finally:
        host.shutdown()
        os.close(master)


def test_the_transport_reads_every_line_an_adapter_sent_at_once() -> None:
    """Lines come many to a read: all are handed on at that wake-up, none left waiting for more bytes."""
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)
    host = SlcanBus(os.ttyname(slave), bitrate=BITRATE, sleep_after_open=0.0)
    received: list[int] = []

    async def body() -> None:
        notifier = _Notifier(host, [lambda msg: received.append(msg.arbitration_id)], loop=asyncio.get_running_loop())
        os.write(master, b"\rt0011AA\r\rt0021BB\rt0031CC\r")  # replies and frames, in one read
        deadline = time.monotonic() + 5.0
        while len(received) < 3 and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        notifier.stop()

    try:
        asyncio.run(body())
    finally:
        host.shutdown()
        os.close(master)
    assert received == [0x001, 0x002, 0x003]
