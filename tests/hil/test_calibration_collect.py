"""Calibration end to end through tetherd: printer9 (``tetherd --sim``) whose simulated winches, over ODrive CAN
(examples/printer9-can.toml) and through the Arduino relay (examples/printer9.toml), hang a true machine that
differs from the settings (anchors 25-50 mm off, encoder zeros up to 30 mm off, 0.05 mm of encoder noise).
``tetherctl calibrate collect`` walks the pattern through tetherd, ``solve`` fits the samples file as written,
``apply`` writes the settings and reloads tetherd; the simulator's true effector then stands where the program puts
it. Also through tetherd: the refusals, release holding the winches where they are, and e-stop and a core crash
while the cables pull; on the relay, its watchdog idling the pulling winches when the host goes silent."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import tomllib
from collections.abc import Awaitable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w

from tests.e2e_util import PRINTER9, REPO, clear_when_at_rest, run, until
from tests.gcode_util import ORIGIN
from tests.hil.conftest import StartHil
from tests.test_calibration import STIFFNESS, perturbed_truth
from tether.daemon.settings import parse_settings
from tether.daemon.sim.cable_truth import TrueMachine
from tether.daemon.transports import relay_protocol as rp
from tether.planners.gcode.options import GcodeOptions
from tether.protocol.cli import main
from tether.protocol.cli_calibrate import move_to
from tether.protocol.client import Client
from tether.protocol.errors import RpcError

pytestmark = [pytest.mark.slow, pytest.mark.hil]

PRINTER9_CAN = REPO / "examples" / "printer9-can.toml"
#: The printed square's corners, G-code frame (the square of tests/gcode_util.py, 10 mm below the effector's home).
CORNERS = [(100.0, 100.0, 690.0), (150.0, 100.0, 690.0), (150.0, 150.0, 690.0), (100.0, 150.0, 690.0)]
#: The true machine's draw: anchors 25-50 mm off, zeros up to 30 mm. Seed 7 (tests/test_calibration.py's) puts the
#: square's corners only 9.9-11.3 mm off with flex compensation on; 8 puts them 15-18 mm off.
SEED = 8
#: The effector's speed limit in these tests (mm/s): the planner's, and the square's moves between its corners.
EFFECTOR_SPEED_MM_S = 760.0
#: printer9's drums: 125.66 mm of cable a turn.
TURNS_PER_MM = 0.0079577


@dataclass(frozen=True)
class Winches:
    """printer9's winches over one transport: its settings file, what sim.state calls each winch's device, how far
    a held winch may be from where it was told to hold (mm: the commands' resolution), and what the tests change in
    the file for this transport alone."""

    settings: Path
    devices: str
    held_within_mm: float
    edits: tuple[tuple[str, str], ...] = ()


TRANSPORTS = {
    # The loop runs at 100 Hz: the simulators' SLCAN link then carries 1900 frames a second, not 3200, which a host
    # busy with make test's other process keeps up with; the 1 s still window still holds 100 readings of each
    # cable. A fast move's end stalls this host's core between ticks for most of a second (skipped ticks; the same
    # with printer9-can as it is, not a calibration matter): the estimates read after it all get one time stamp
    # and look lost within a 1 s window. Counted over 5 s, the link's loss check still sees a link that loses. The
    # heartbeats likewise: a gap of 0.33 s was seen as the nine winches went to torque mode on a busy host, so
    # five periods are allowed, not three.
    "odrive_can": Winches(PRINTER9_CAN, "nodes", 1e-3, (
        ("rate_hz = 250", "rate_hz = 100"),
        ("missed_heartbeats = 3\n", "missed_heartbeats = 5\nloss_window_s = 5.0\nmax_frame_loss = 0.3\n"))),
    # printer9's own 250 Hz: the relay reads each board's motors in turn, one a tick, so the still window holds
    # 125 readings of each cable (at 100 Hz it would hold 50, and the zeros came out up to 0.50 mm off in 20
    # draws of the noise, offline). Its `p` lines carry 4 decimals of a turn: half of 1e-4 turn is 6.3 um of cable.
    "arduino_uart": Winches(PRINTER9, "slots", 0.5 * 10.0 ** -rp.POS_DECIMALS / TURNS_PER_MM + 1e-6),
}


@pytest.fixture(params=sorted(TRANSPORTS))
def kind(request: pytest.FixtureRequest) -> str:
    name: str = request.param
    return name


def settings_text(truth: dict[str, Any] | None, kind: str = "odrive_can") -> str:
    """printer9 over ``kind`` with the cables' stiffness known (so the fit takes the stretch at the collect tension
    off, and flex compensation takes it off the print), and a collect that fits the test's time: the pattern over
    the central half of the build volume (the full volume is 15 m of travel) and the default 1 s still window: 100
    readings averaged per pose take the 0.05 mm noise down to 0.005 mm, which the fit turns into zeros up to about
    0.35 mm off (30 readings gave up to 0.52, 80 up to 0.40 in 20 draws of the noise). Edited as text, as an
    operator's file is: ``apply`` edits it in place."""
    winches = TRANSPORTS[kind]
    text = winches.settings.read_text(encoding="utf-8")
    for old, new in winches.edits:
        assert old in text, f"{winches.settings.name} has no {old!r} to edit"
        text = text.replace(old, new)
    # Flex compensation on: the corners then show what calibration leaves, not also the 0.3-0.4 mm that the cables'
    # stretch under the effector's weight costs without it (docs/machines/calibration.md).
    text = text.replace("tension_max_n = 2500.0\n", f"tension_max_n = 2500.0\nstiffness_n_per_mm_m = {STIFFNESS}\n"
                        "flex_compensation = true\n")
    # The tour between poses is 7.3 m, 2.6 m of it up and down: at printer9's 50 mm/s in z it takes a minute. Here
    # the winches are twice as fast (800 mm/s, 6000 mm/s²) and the effector about as fast as a cable, in z too.
    text = text.replace("max_speed_mm_s = 400.0\nmax_accel_mm_s2 = 3000.0\n",
                        "max_speed_mm_s = 800.0\nmax_accel_mm_s2 = 6000.0\n")
    v = EFFECTOR_SPEED_MM_S
    text = text.replace("max_speed_mm_s = 300.0\nmax_accel_mm_s2 = 2500.0\n",
                        f"max_speed_mm_s = {v}\nmax_accel_mm_s2 = 4000.0\n"
                        f"axis_max_speed_mm_s = {{ x = {v}, y = {v}, z = {v}, e = 120.0 }}\n"
                        "axis_max_accel_mm_s2 = { x = 4000.0, y = 4000.0, z = 4000.0, e = 10000.0 }\n")
    text += "\n[planner.options.calibration]\npattern_share = 0.5\n"
    if truth is not None:
        text += "\n" + tomli_w.dumps({"transports": {"winches": {"options": {"truth": truth}}}})
    return text


def true_machine(kind: str) -> tuple[dict[str, Any], TrueMachine]:
    truth = perturbed_truth(SEED)
    options = GcodeOptions.model_validate(parse_settings(tomllib.loads(settings_text(None, kind)), "n").planner.options)
    as_toml = json.loads(truth.model_dump_json(exclude_none=True))
    return as_toml, TrueMachine(options, truth)


async def effector(client: Client) -> np.ndarray:
    state = await client.call("sim.state")
    return np.array(state["transports"]["winches"]["effector_mm"])


async def corner_errors(client: Client) -> list[float]:
    """Move to each corner of the square (a job each, through the planner and limits layer, at full speed: the
    first comes from wherever collect left the effector); how far the true effector stands from the program's
    point there."""
    errors = []
    for corner in CORNERS:
        await move_to(client, np.array(corner), 60.0 * EFFECTOR_SPEED_MM_S, "square corner")
        errors.append(float(np.linalg.norm(await effector(client) - (ORIGIN + np.array(corner)))))
    return errors


def test_collect_solve_apply_through_tetherd_recovers_the_true_machine(hil: StartHil, tmp_path: Path,
                                                                       kind: str) -> None:
    truth_toml, truth = true_machine(kind)
    config = tmp_path / TRANSPORTS[kind].settings.name
    config.write_text(settings_text(truth_toml, kind), encoding="utf-8")
    machine = hil(config, simulated=["winches"])
    sock, settings = machine.daemon.socket_path, str(machine.daemon.settings_path)

    async def square() -> list[float]:
        async with await machine.client() as client:
            return await corner_errors(client)

    before = run(square(), timeout=30.0)
    samples, result = tmp_path / "samples.json", tmp_path / "result.json"
    assert main(["calibrate", "collect", "--config", settings, "--out", str(samples), "--socket", sock]) == 0
    collected = json.loads(samples.read_text())
    assert len(collected["samples"]) == 20
    assert main(["calibrate", "solve", str(samples), "--config", settings, "--out", str(result)]) == 0
    fit = json.loads(result.read_text())
    cables = fit["cables"]
    anchors = np.array([fit["anchors_mm"][c] for c in cables])
    zeros = np.array([fit["zero_offset_mm"][c] for c in cables])
    anchor_error = np.linalg.norm(anchors - truth.geometry.anchors, axis=1)
    zero_error = np.abs(zeros - truth.zero_offset_mm)
    assert main(["calibrate", "apply", str(result), "--config", settings, "--socket", sock]) == 0
    after = run(square(), timeout=30.0)
    print(f"anchors within {anchor_error.max():.3f} mm, zeros within {zero_error.max():.3f} mm; square corners "
          f"{min(before):.1f}-{max(before):.1f} mm off before, {min(after):.3f}-{max(after):.3f} mm after")
    assert fit["flags"] == []
    assert anchor_error.max() < 1.0, anchor_error
    assert zero_error.max() < 0.5, zero_error
    assert min(before) > 10.0, before
    assert max(after) < 0.5, after


def winch_modes(state: dict[str, Any]) -> set[str]:
    """Each winch's axis state and control mode, as the simulated devices (CAN nodes, relay slots) show them."""
    devices = state["transports"]["winches"]
    return {f"{d['state']}/{d['control_mode']}" for d in devices.get("nodes", devices.get("slots", {})).values()}


async def feedback(client: Client) -> np.ndarray:
    return np.array([axis["feedback"] for axis in (await client.call("status"))["axes"][:9]])


def collect_in_thread(settings: str, sock: str, out: Path, *extra: str) -> Awaitable[int]:
    """``tetherctl calibrate collect`` as a user runs it (its own event loop), beside the test's client."""
    return asyncio.to_thread(main, ["calibrate", "collect", "--config", settings, "--out", str(out), "--socket", sock,
                                    *extra])


def test_through_tetherd_collect_is_refused_during_a_job_and_estop_cuts_the_pulling_winches(
        hil: StartHil, tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str) -> None:
    config = tmp_path / TRANSPORTS[kind].settings.name
    config.write_text(settings_text({"zero_offset_mm": {"cable3": 6.0}, "stiffness_n_per_mm_m": STIFFNESS}, kind))
    machine = hil(config, simulated=["winches"])
    sock, settings = machine.daemon.socket_path, str(machine.daemon.settings_path)
    samples = tmp_path / "samples.json"

    async def body() -> None:
        async with await machine.client() as client:
            await client.call("load", {"program": "G1 Z600 F600\n", "name": "lift"})
            await client.call("start")
            capsys.readouterr()
            assert await collect_in_thread(settings, sock, samples) == 2
            assert ("error: the machine is running with job lift loaded: collect --pattern moves it, so it starts "
                    "from idle") in " ".join(capsys.readouterr().err.split())
            assert await collect_in_thread(settings, sock, samples, "--manual") == 1
            refused = capsys.readouterr().err
            assert "error: busy: cannot tension the cables while running: only from idle or ready" in refused
            assert not samples.exists()
            await client.call("stop")
            await until(lambda: client.call("status"), lambda s: s["state"] == "idle", timeout=10.0, what="idle")
            at_rest = await feedback(client)
            held = await client.call("calibrate.tension")
            assert held["transports"] == ["winches"] and held["tension_n"] == 10.0
            assert (await client.call("status"))["tension_n"] == 10.0
            with pytest.raises(RpcError, match="cannot load while the cables are tensioned"):
                await client.call("load", {"program": "G1 Z600 F600\n", "name": "lift"})
            reading = await client.call("calibrate.sample", {"name": "here"})
            assert len(reading["readings_mm"]) == 9 and reading["count"] >= 4
            # The winches pulled: the true cables are not where the settings put them (cable3 reads 6 mm long).
            assert np.max(np.abs(np.array(reading["readings_mm"]) - at_rest)) > 1.0
            tight = await feedback(client)
            assert (await client.call("calibrate.release"))["released"] is True
            await until(lambda: client.call("sim.state"), lambda s: winch_modes(s) == {"CLOSED_LOOP_CONTROL/position"},
                        timeout=5.0, what="position control after release")
            # Nothing moves: the winches hold where their encoders were, to the commands' resolution, watched for
            # a quarter of a second.
            for _ in range(25):
                np.testing.assert_allclose(await feedback(client), tight, atol=TRANSPORTS[kind].held_within_mm)
                await asyncio.sleep(0.01)

            # E-stop while collect has the cables pulling: the drives are cut at once, collect stops and says why.
            collecting = asyncio.ensure_future(collect_in_thread(settings, sock, samples))
            await until(lambda: client.call("status"), lambda s: s["tension_n"] is not None, timeout=10.0,
                        what="collect tensions the cables at its first pose")
            assert winch_modes(await client.call("sim.state")) == {"CLOSED_LOOP_CONTROL/torque"}
            await client.call("estop", {"reason": "test"})
            cut = await until(lambda: client.call("sim.state"), lambda s: winch_modes(s) <= {"IDLE/torque"},
                              timeout=1.0, what="every winch idle")
            assert winch_modes(cut) == {"IDLE/torque"}  # cut: the drives pull nothing
            assert await collecting == 1
            assert "error: fault: the cables are not tensioned: estop, test" in capsys.readouterr().err
            status = await client.call("status")
            assert (status["state"], status["tension_n"]) == ("estop", None)
            # Latched: nothing pulls again until clear, and clear brings position control back, not torque.
            with pytest.raises(RpcError, match="cannot tension the cables while estop"):
                await client.call("calibrate.tension")
            assert winch_modes(await client.call("sim.state")) == {"IDLE/torque"}
            await clear_when_at_rest(client)
            await until(lambda: client.call("sim.state"),
                        lambda s: winch_modes(s) == {"CLOSED_LOOP_CONTROL/position"}, timeout=5.0,
                        what="position control after clear")

    run(body(), timeout=60.0)


def test_a_core_crash_while_tensioned_leaves_the_winches_in_position_control(hil: StartHil, tmp_path: Path,
                                                                            kind: str) -> None:
    config = tmp_path / TRANSPORTS[kind].settings.name
    config.write_text(settings_text({"stiffness_n_per_mm_m": STIFFNESS}, kind))
    machine = hil(config, simulated=["winches"])

    async def body() -> None:
        async with await machine.client() as client:
            await client.call("calibrate.tension")
            os.kill(machine.daemon.child("tether.daemon.core"), signal.SIGKILL)
            restarted = await until(lambda: _status(client), lambda s: s is not None and s["state"] == "fault",
                                    timeout=20.0, what="the core restarted in fault")
            assert restarted is not None and restarted["tension_n"] is None
            state = await client.call("sim.state")
            assert winch_modes(state) == {"CLOSED_LOOP_CONTROL/position"}

    run(body(), timeout=40.0)


def test_through_tetherd_the_relay_watchdog_idles_the_pulling_winches_when_the_host_goes_silent(
        hil: StartHil, tmp_path: Path) -> None:
    config = tmp_path / PRINTER9.name
    config.write_text(settings_text({"stiffness_n_per_mm_m": STIFFNESS}, "arduino_uart"))
    machine = hil(config, simulated=["winches"])

    async def body() -> None:
        async with await machine.client() as client:
            await client.call("calibrate.tension")
            await until(lambda: client.call("sim.state"), lambda s: winch_modes(s) == {"CLOSED_LOOP_CONTROL/torque"},
                        timeout=5.0, what="the winches pulling")
            core = machine.daemon.child("tether.daemon.core")
            os.kill(core, signal.SIGSTOP)  # a hung host: no setpoints, no heartbeats, no e-stop from it either
            try:
                await until(lambda: client.call("sim.state"), lambda s: winch_modes(s) == {"IDLE/torque"},
                            timeout=5.0, what="the relay's watchdog idling every winch")
            finally:
                os.kill(core, signal.SIGCONT)
            faulted = await until(lambda: client.call("status"), lambda s: s["state"] == "fault", timeout=10.0,
                                  what="the host hearing why, once it runs again")
            assert faulted["reason"] == "winches: relay: the relay's host-silence watchdog fired and idled every motor"
            assert faulted["tension_n"] is None
            # Latched: nothing pulls until clear (the return to position control reached idle motors), and clear
            # arms them in position control, never pulling.
            assert winch_modes(await client.call("sim.state")) <= {"IDLE/torque", "IDLE/position"}
            with pytest.raises(RpcError, match="cannot tension the cables while fault"):
                await client.call("calibrate.tension")
            await clear_when_at_rest(client)
            await until(lambda: client.call("sim.state"),
                        lambda s: winch_modes(s) == {"CLOSED_LOOP_CONTROL/position"}, timeout=5.0,
                        what="position control after clear")

    run(body(), timeout=40.0)


async def _status(client: Client) -> dict[str, Any] | None:
    try:
        return await client.call("status")
    except RpcError:  # between the crash and the restart
        await asyncio.sleep(0.05)
        return None
