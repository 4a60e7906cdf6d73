"""The real, unmodified Moonraker (from the package index, in its own venv) drives a tether printer.

One tetherd --sim on printer9 with the Klippy endpoint on and one Moonraker on it serve the whole module; every
test talks to Moonraker's own HTTP and WebSocket API (as Mainsail, Fluidd, a slicer or Home Assistant would) and
checks what tether itself reports on its own socket. Mainsail, when its build is there, runs against the same
pair in headless Chromium. The tests that restart a process come last.
"""

from __future__ import annotations

import asyncio
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.browser.harness import browser, chromium
from tests.e2e_util import rpc_sync, run
from tests.moonraker_util import MAINSAIL, Sandbox, Socket, serve_client
from tests.shared import BENCHY

#: printer9's home in the G-code frame: the effector's home (0, 0, 1000) less the G-code origin (-125, -105, 300).
PRINTER9_HOME = [125.0, 105.0, 700.0]

# The first test's setup may install Moonraker into its cached venv (a minute or two, once per version).
pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def box(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Sandbox]:
    sandbox = Sandbox.create(tmp_path_factory.mktemp("moonraker"))
    try:
        sandbox.start_tetherd()
        sandbox.start_moonraker()
        yield sandbox
    finally:
        problems = sandbox.close()
    if problems:
        pytest.fail("\n".join(problems), pytrace=False)


def tether(box: Sandbox) -> dict[str, Any]:
    """tether's own status, from its own socket."""
    reply = rpc_sync(box.tether_socket, "status", timeout=5.0)
    assert "result" in reply, reply
    result: dict[str, Any] = reply["result"]
    return result


def benchy(box: Sandbox) -> str:
    """benchy in Moonraker's gcodes folder (uploaded through Moonraker when a test before has not)."""
    if not (box.gcodes / "benchy.gcode").is_file():
        status, body = box.upload("/server/files/upload", "benchy.gcode", BENCHY.read_bytes())
        assert status in (200, 201), body
    return "benchy.gcode"


def idle(box: Sandbox) -> None:
    """Leave the printer as the next test expects it: no print, no e-stop."""
    state = tether(box)["state"]
    if state in ("estop", "fault"):
        box.post("/printer/firmware_restart")
    if tether(box)["state"] not in ("idle",):
        box.http("POST", "/printer/print/cancel", b"")
    box.wait("tether idle", lambda: tether(box)["state"], lambda s: s == "idle", timeout=30)
    box.wait_klippy("ready")
    # Moonraker learns a print's end from the next status update (4 a second), not from our queries: until it
    # has, it takes the printer for busy and an upload with print=true does not start.
    box.wait("Moonraker's last job finished", lambda: box.get("/server/history/list?limit=1")["jobs"],
             lambda jobs: not jobs or jobs[0]["status"] != "in_progress", timeout=10)


def test_moonraker_finds_a_ready_printer_with_the_objects_clients_read(box: Sandbox) -> None:
    info = box.get("/server/info")
    assert info["klippy_state"] == "ready" and info["missing_klippy_requirements"] == []
    assert info["failed_components"] == []
    objects = box.get("/printer/objects/list")["objects"]
    for name in ("webhooks", "print_stats", "virtual_sdcard", "toolhead", "gcode_move", "pause_resume",
                 "idle_timeout", "display_status", "motion_report", "configfile", "extruder", "tether"):
        assert name in objects
    assert "heater_bed" not in objects  # tether controls no heaters: none is made up
    status = box.query(extruder=None, heaters=None, tether=None, toolhead=None, configfile="settings")
    assert "temperature" not in status["extruder"] and "target" not in status["extruder"]
    assert status["heaters"]["available_heaters"] == []
    own = tether(box)
    assert status["tether"]["lengths_mm"] == pytest.approx([a["setpoint"] for a in own["axes"][:9]], abs=1e-2)
    assert len(status["tether"]["tensions_n"]) == 9 and status["tether"]["tension_feasible"] is True
    assert status["toolhead"]["homed_axes"] == "xyz"
    assert status["configfile"]["settings"]["virtual_sdcard"]["path"] == str(box.gcodes.resolve())


def test_a_print_uploaded_started_paused_sped_up_resumed_and_cancelled_through_moonraker(box: Sandbox) -> None:
    status, body = box.upload("/server/files/upload", "benchy.gcode", BENCHY.read_bytes())
    assert status == 201 or status == 200, body
    assert (box.gcodes / "benchy.gcode").read_bytes() == BENCHY.read_bytes()

    async def body_() -> None:
        ws = await Socket.open(box)
        try:
            reply = await ws.call("printer.objects.subscribe", objects={
                "print_stats": None, "virtual_sdcard": None, "gcode_move": ["speed_factor"],
                "pause_resume": None})
            assert reply["result"]["status"]["print_stats"]["state"] == "standby", reply
            await ws.call("printer.gcode.script", script="M220 S100")
            reply = await ws.call("printer.print.start", filename="benchy.gcode")
            assert reply.get("result") == "ok", reply
            await ws.until("print_stats printing", lambda: ws.latest("print_stats", "state") == "printing")
            assert ws.latest("print_stats", "filename") == "benchy.gcode"
            assert tether(box)["state"] == "running" and tether(box)["job"]["name"] == "benchy.gcode"
            first = await _progress_after(ws, 0.0)
            second = await _progress_after(ws, first)
            assert 0 < first < second < 1
            assert ws.latest("virtual_sdcard", "is_active") is True

            # A console move while the print runs is refused, with Klipper's kind of text, and nothing queued.
            reply = await ws.call("printer.gcode.script", script="G91\nG1 X10 F3000")
            assert "Printer is busy" in reply["error"]["message"], reply
            assert tether(box)["job"]["name"] == "benchy.gcode"

            reply = await ws.call("printer.print.pause")
            assert reply.get("result") == "ok", reply
            await ws.until("print_stats paused", lambda: ws.latest("print_stats", "state") == "paused")
            assert ws.latest("pause_resume", "is_paused") is True
            assert tether(box)["state"] == "paused"

            reply = await ws.call("printer.print.resume")
            assert reply.get("result") == "ok", reply
            await ws.until("print_stats printing again", lambda: ws.latest("print_stats", "state") == "printing")
            assert tether(box)["state"] == "running"

            reply = await ws.call("printer.gcode.script", script="M220 S150")
            assert reply.get("result") == "ok", reply
            await ws.until("speed factor 1.5", lambda: ws.latest("gcode_move", "speed_factor") == 1.5)
            assert tether(box)["job"]["speed_factor"] == pytest.approx(1.5)

            reply = await ws.call("printer.print.cancel")
            assert reply.get("result") == "ok", reply
            await ws.until("print_stats cancelled", lambda: ws.latest("print_stats", "state") == "cancelled")
            box.wait("tether idle", lambda: tether(box)["state"], lambda s: s == "idle")
            assert tether(box)["job"] is None
            await ws.call("printer.gcode.script", script="M220 S100")
        finally:
            await ws.close()

    try:
        run(body_(), timeout=120)
    finally:
        idle(box)
    history = box.get("/server/history/list?limit=1")["jobs"]
    assert history and history[0]["filename"] == "benchy.gcode" and history[0]["status"] == "cancelled"


async def _progress_after(ws: Socket, before: float) -> float:
    await ws.until(f"virtual_sdcard.progress past {before}",
                   lambda: (ws.latest("virtual_sdcard", "progress") or 0.0) > before)
    value: float = ws.latest("virtual_sdcard", "progress")
    return value


def test_a_console_jog_moves_through_the_planner_and_an_impossible_one_is_refused(box: Sandbox) -> None:
    idle(box)

    async def body_() -> None:
        ws = await Socket.open(box)
        try:
            before = box.query(toolhead="position")["toolhead"]["position"]
            cables_before = [a["setpoint"] for a in tether(box)["axes"][:9]]
            reply = await ws.call("printer.gcode.script", script="G91\nG1 X10 F3000\nG90\nM114")
            assert reply.get("result") == "ok", reply
            after = box.query(toolhead="position")["toolhead"]["position"]
            assert after[0] == pytest.approx(before[0] + 10.0, abs=0.05)
            assert after[1:3] == pytest.approx(before[1:3], abs=0.05)
            await ws.until("M114's answer", lambda: any(line.startswith("X:") for line in ws.console()))
            x = float(next(line for line in ws.console() if line.startswith("X:")).split()[0][2:])
            assert x == pytest.approx(after[0], abs=0.05)
            cables_after = [a["setpoint"] for a in tether(box)["axes"][:9]]
            assert max(abs(a - b) for a, b in zip(cables_after, cables_before, strict=True)) > 1.0

            reply = await ws.call("printer.gcode.script", script="G91\nG1 Z-5000 F3000\nG90")
            assert "error" in reply and "G1 Z-5000 F3000" in reply["error"]["message"], reply  # the typed line
            await ws.until("the refusal on the console",
                           lambda: any(line.startswith("!!") and "line" in line for line in ws.console()))
            assert box.query(toolhead="position")["toolhead"]["position"] == pytest.approx(after, abs=0.05)

            reply = await ws.call("printer.gcode.script", script="G28")
            assert reply.get("result") == "ok", reply
            home = box.query(toolhead="position")["toolhead"]["position"]
            assert home[:3] == pytest.approx(PRINTER9_HOME, abs=0.05)
        finally:
            await ws.close()

    run(body_(), timeout=60)


def test_a_slicer_uploads_and_prints_the_octoprint_way(box: Sandbox) -> None:
    idle(box)
    status, body = box.upload("/api/files/local", "slicer.gcode", BENCHY.read_bytes(), {"print": "true"})
    assert status in (200, 201), body
    assert body.get("print_started") is True or body.get("done") is True, body
    box.wait("print_stats printing slicer.gcode", lambda: box.query(print_stats=None)["print_stats"],
             lambda s: s["state"] == "printing" and s["filename"] == "slicer.gcode", timeout=30)
    assert tether(box)["job"]["name"] == "slicer.gcode"
    # What a slicer polls after its upload: OctoPrint's own shape (no "result" wrapper), from status updates.
    box.wait("OctoPrint's /api/job printing", lambda: box.http("GET", "/api/job")[1]["state"],
             lambda s: s == "Printing", timeout=10)
    box.post("/printer/print/cancel")
    box.wait("cancelled", lambda: box.query(print_stats="state")["print_stats"]["state"],
             lambda s: s == "cancelled")
    idle(box)


def test_a_short_print_runs_to_its_end(box: Sandbox) -> None:
    idle(box)
    # A square near home (printer9's effector rests at Z 700 in the G-code frame): a few seconds of motion.
    program = b"G21\nG90\nM83\nG1 X120 Y100 Z700 F6000\nG1 X140 Y100 E1.0 F3000\nG1 X140 Y120 E1.0\n"
    status, body = box.upload("/server/files/upload", "square.gcode", program, {"print": "true"})
    assert status in (200, 201), body
    done = box.wait("print_stats complete", lambda: box.query(print_stats=None, virtual_sdcard=None),
                    lambda s: s["print_stats"]["state"] == "complete", timeout=60)
    assert done["virtual_sdcard"]["progress"] == 1.0
    assert done["print_stats"]["filament_used"] == pytest.approx(2.0, abs=0.05)
    assert done["print_stats"]["print_duration"] > 0
    assert tether(box)["state"] == "idle" and tether(box)["job"] is None
    box.wait("the job in Moonraker's history", lambda: box.get("/server/history/list?limit=1")["jobs"],
             lambda jobs: jobs and jobs[0]["filename"] == "square.gcode" and jobs[0]["status"] == "completed")


def test_a_refused_program_names_its_line_on_the_console(box: Sandbox) -> None:
    idle(box)
    program = b"G21\nG90\nG1 X10 Y10 Z0.3 F1200\nG1 X5000 Y10 F1200\n"
    status, body = box.upload("/server/files/upload", "too_far.gcode", program)
    assert status in (200, 201), body

    async def body_() -> None:
        ws = await Socket.open(box)
        try:
            reply = await ws.call("printer.print.start", filename="too_far.gcode")
            assert "error" in reply and "line 4" in reply["error"]["message"], reply
            await ws.until("the refusal with its line on the console",
                           lambda: any(line.startswith("!!") and "line 4" in line for line in ws.console()))
        finally:
            await ws.close()

    run(body_(), timeout=60)
    assert tether(box)["state"] == "idle"
    assert box.query(print_stats="state")["print_stats"]["state"] != "printing"


def test_emergency_stop_from_moonraker_latches_tether_and_firmware_restart_clears_it(box: Sandbox) -> None:
    idle(box)

    async def body_() -> None:
        ws = await Socket.open(box)
        try:
            await ws.call("printer.objects.subscribe", objects={"webhooks": None})
            reply = await ws.call("printer.emergency_stop")
            assert reply.get("result") == "ok", reply
            await ws.until("the e-stop's reason on the console",
                           lambda: any("Emergency stop" in line for line in ws.console()))
        finally:
            await ws.close()

    run(body_(), timeout=60)
    own = tether(box)
    assert own["state"] == "estop" and "emergency_stop" in own["reason"]
    box.wait_klippy("shutdown", timeout=10)
    reply = box.query(webhooks=None)["webhooks"]
    assert reply["state"] == "shutdown" and "Emergency stop" in reply["state_message"]
    # Still latched: a move is refused until it is cleared.
    status, body = box.http("POST", "/printer/gcode/script?script=G28", b"")
    assert status == 400 and "estop" in body["error"]["message"], body
    assert tether(box)["state"] == "estop"
    box.post("/printer/firmware_restart")
    box.wait("tether idle", lambda: tether(box)["state"], lambda s: s == "idle")
    box.wait_klippy("ready", timeout=10)


def test_a_fault_mid_print_reaches_the_console_and_print_stats(box: Sandbox) -> None:
    """The relay's link vanishing mid-print (its simulator's fault): tether faults, and Moonraker's clients see
    why: the console line, print_stats in error with the reason, Klipper's shutdown state; once the link is back,
    FIRMWARE_RESTART clears the fault and RESUME continues the print."""
    idle(box)

    async def body_() -> None:
        ws = await Socket.open(box)
        try:
            await ws.call("printer.objects.subscribe", objects={"print_stats": ["state", "message"]})
            reply = await ws.call("printer.print.start", filename=benchy(box))
            assert reply.get("result") == "ok", reply
            await ws.until("printing", lambda: ws.latest("print_stats", "state") == "printing")
            reply_ = rpc_sync(box.tether_socket, "sim.inject", {"transport": "winches", "fault": "vanish"})
            assert "result" in reply_, reply_
            await ws.until("the fault on the console",
                           lambda: any(line.startswith("!! tether fault") and "winches" in line
                                       for line in ws.console()))
            await ws.until("print_stats in error", lambda: ws.latest("print_stats", "state") == "error")
            assert "winches" in ws.latest("print_stats", "message")
        finally:
            await ws.close()

    try:
        run(body_(), timeout=60)
        assert tether(box)["state"] == "fault"
        box.wait_klippy("shutdown", timeout=10)
    finally:
        rpc_sync(box.tether_socket, "sim.inject", {"transport": "winches", "fault": "clear"})
    box.wait("FIRMWARE_RESTART accepted once the link is back",
             lambda: box.http("POST", "/printer/firmware_restart", b"")[0], lambda code: code == 200)
    box.wait_klippy("ready", timeout=10)
    # tether kept the job through the fault: RESUME continues it where it stopped (Klipper's could not).
    assert tether(box)["state"] == "ready" and tether(box)["job"]["name"] == "benchy.gcode"
    box.post("/printer/print/resume")
    box.wait("printing again", lambda: box.query(print_stats="state")["print_stats"]["state"],
             lambda state: state == "printing")
    assert tether(box)["state"] == "running"
    box.post("/printer/print/cancel")
    box.wait("cancelled", lambda: box.query(print_stats="state")["print_stats"]["state"],
             lambda state: state == "cancelled")
    idle(box)


@pytest.mark.filterwarnings("ignore:float parameter 'receive_timeout' is deprecated:DeprecationWarning")
def test_home_assistants_moonraker_client_follows_status_updates(box: Sandbox) -> None:
    moonraker_api = pytest.importorskip("moonraker_api", reason="Home Assistant's moonraker-api client is "
                                        "not installed (pip install moonraker-api; it is in the test extra)")
    idle(box)

    async def body_() -> None:
        class Listener(moonraker_api.MoonrakerListener):  # type: ignore[misc,name-defined]
            def __init__(self) -> None:
                self.updates: list[dict[str, Any]] = []

            async def on_notification(self, method: str, data: Any) -> None:
                if method == "notify_status_update":
                    self.updates.append(data[0])

        listener = Listener()
        client = moonraker_api.MoonrakerClient(listener, "127.0.0.1", box.port, loop=asyncio.get_running_loop())
        assert await client.connect()
        try:
            assert await client.get_klipper_status() == "ready"
            assert "tether" in (await client.get_supported_modules() or [])
            first = await client.call_method("printer.objects.subscribe",
                                             objects={"toolhead": ["position"], "tether": ["lengths_mm"]})
            x0 = first["status"]["toolhead"]["position"][0]
            await client.call_method("printer.gcode.script", script="G91\nG1 X-20 F3000\nG90")
            deadline = time.monotonic() + 10
            while not any("toolhead" in u and abs(u["toolhead"]["position"][0] - (x0 - 20)) < 0.05
                          for u in listener.updates):
                assert time.monotonic() < deadline, f"no status update reached x {x0 - 20}: {listener.updates[-3:]}"
                await asyncio.sleep(0.05)
            assert any("tether" in u for u in listener.updates)
            await client.call_method("printer.gcode.script", script="G28")
        finally:
            await client.disconnect()

    run(body_(), timeout=60)


def mainsail_build() -> Path:
    return Path(os.environ.get("TETHER_MAINSAIL") or MAINSAIL)


def _missing() -> str | None:
    if not (mainsail_build() / "index.html").is_file():
        return (f"no Mainsail build at {mainsail_build()} (set TETHER_MAINSAIL to a folder holding a production "
                "build's index.html)")
    if chromium() is None:
        return "no Chromium on this machine (Debian: apt-get install chromium)"
    try:
        import playwright  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install '.[browser]')"
    return None


@pytest.mark.slow
def test_mainsail_in_chromium_connects_and_its_console_jogs(box: Sandbox, tmp_path: Path) -> None:
    """An unmodified Mainsail build (``../shared/clients/mainsail`` or $TETHER_MAINSAIL), served on loopback with
    its config.json pointing at this Moonraker, in headless Chromium."""
    why = _missing()
    if why is not None:
        pytest.skip(f"Mainsail test skipped: {why}")
    idle(box)
    run(_jog(box, "G28"), timeout=30)
    url, server = serve_client(mainsail_build(), box.port)
    try:
        _drive_mainsail(box, url, tmp_path)
    finally:
        server.shutdown()


def _drive_mainsail(box: Sandbox, url: str, tmp_path: Path) -> None:
    with browser() as chrome:
        page = chrome.new_page(viewport={"width": 1280, "height": 800})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        box.wait("Mainsail's WebSocket", lambda: box.get("/server/info")["websocket_count"], lambda n: n >= 1,
                 timeout=30)
        # The dashboard shows the toolhead's x from tether's status (printer9 at home: 125 in the G-code frame).
        page.wait_for_function("document.body.innerText.includes('125.00')", timeout=30_000)
        # A jog typed into Mainsail's console moves tether's effector, and the dashboard follows.
        console = page.locator("textarea").first
        for line in ("G91", "G1 X10 F3000", "G90"):
            console.fill(line)
            console.press("Enter")
            page.wait_for_timeout(300)
        page.wait_for_function("document.body.innerText.includes('135.00')", timeout=30_000)
        assert box.query(toolhead="position")["toolhead"]["position"][0] == pytest.approx(135.0, abs=0.05)
        page.screenshot(path=str(tmp_path / "mainsail.png"))
        assert not errors, f"Mainsail raised: {errors}"


_PEER = """
import json, os, socket, sys
os.setgid(65534); os.setuid(65534)
s = socket.socket(socket.AF_UNIX)
try:
    s.connect(sys.argv[1])
except PermissionError:
    print(json.dumps("no access")); sys.exit()
out = []
for request in ({"id": 1, "method": "info"}, {"id": 2, "method": "gcode/script", "params": {"script": "G28"}}):
    s.sendall(json.dumps(request).encode() + b"\\x03")
    data = b""
    while not data.endswith(b"\\x03"):
        data += s.recv(65536)
    out.append(json.loads(data[:-1]))
print(json.dumps(out))
"""


def test_the_klippy_socket_keeps_tethers_access_rules(box: Sandbox) -> None:
    """Mode 0660: another user cannot connect; one who can (here the socket opened up to everyone) gets what
    tether's settings give them, read access by default: queries yes, G-code no."""
    if os.getuid() != 0:
        pytest.skip("needs root, to run a peer as another user (nobody)")
    import json
    import subprocess
    import sys

    def peer() -> Any:
        done = subprocess.run([sys.executable, "-c", _PEER, box.klippy_socket], capture_output=True, text=True,
                              timeout=20, check=True)
        return json.loads(done.stdout)

    folder = Path(box.klippy_socket).parent
    assert oct(os.stat(box.klippy_socket).st_mode & 0o777) == "0o660"
    folder_mode = os.stat(folder).st_mode & 0o777
    os.chmod(folder, 0o755)
    try:
        assert peer() == "no access"
        os.chmod(box.klippy_socket, 0o666)
        info, script = peer()
    finally:
        os.chmod(box.klippy_socket, 0o660)
        os.chmod(folder, folder_mode)
    assert info["result"]["state"] == "ready"
    assert "needs control access" in script["error"]["message"], script


# ----- robustness (these restart processes: last) --------------------------------------------------------------


def _pings(box: Sandbox, seconds: float) -> tuple[list[float], int, int, int]:
    """tether's own socket answering ping for ``seconds``: latencies, and the loop's (ticks, late ticks, skipped
    ticks) then."""
    before = tether(box)["loop"]
    latencies = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        start = time.perf_counter()
        reply = rpc_sync(box.tether_socket, "ping", timeout=5.0)
        latencies.append(time.perf_counter() - start)
        assert "result" in reply, reply
        time.sleep(0.02)
    after = tether(box)["loop"]
    return (latencies, after["ticks"] - before["ticks"], after["late_ticks"] - before["late_ticks"],
            after["skipped_ticks"] - before["skipped_ticks"])


_FLOOD = """
import asyncio, sys, time
import aiohttp

async def main(url: str, seconds: float) -> None:
    count, end = 0, time.monotonic() + seconds
    async with aiohttp.ClientSession() as session:
        async def client() -> None:
            nonlocal count
            while time.monotonic() < end:
                async with session.get(url + "/printer/objects/query?toolhead&tether&print_stats") as reply:
                    assert reply.status == 200
                    await reply.read()
                count += 1
        await asyncio.gather(*(client() for _ in range(16)))
    print(count)

asyncio.run(main(sys.argv[1], float(sys.argv[2])))
"""


def test_a_client_flood_through_moonraker_leaves_tethers_socket_and_loop_alone(box: Sandbox) -> None:
    idle(box)
    # Both phases while benchy prints (the loop at its full rate, the planner busy), the baseline just before.
    box.post(f"/printer/print/start?filename={benchy(box)}")
    box.wait("printing", lambda: tether(box)["state"], lambda s: s == "running")
    baseline, base_ticks, base_late, base_skipped = _pings(box, 2.0)

    # The flood comes from a process of its own at nice 19: the clients of a printer's Moonraker are other
    # computers, and in this process it would share the GIL with the pings that measure tetherd.
    flood = subprocess.Popen(["nice", "-n", "19", sys.executable, "-c", _FLOOD, box.url, "4.0"],
                             stdout=subprocess.PIPE, text=True)
    time.sleep(0.5)
    loaded, ticks, late, skipped = _pings(box, 3.0)
    out, _ = flood.communicate(timeout=30)
    requests = int(out.strip() or 0)
    assert tether(box)["state"] == "running"
    idle(box)
    assert requests > 50, f"the flood sent only {requests} requests"
    # Ratios against the baseline measured just before: tether answers its own socket about as fast, and its loop
    # keeps time: it skips no more deadlines than before (a loop the flood stalled skips most of them), and its
    # share of late ticks grows by a tenth at most (a late tick is a wake-up a millisecond late, which any busy
    # process on the other core brings: Moonraker serving the flood at nice 0, make test's other pytest process).
    figures = (f"{requests} requests; ping median {statistics.median(baseline) * 1e3:.2f} ms before, "
               f"{statistics.median(loaded) * 1e3:.2f} ms during; late ticks {base_late}/{base_ticks} before, "
               f"{late}/{ticks} during; skipped {base_skipped} before, {skipped} during")
    print(figures)
    assert statistics.median(loaded) < 10 * statistics.median(baseline), figures
    assert skipped / max(ticks, 1) <= base_skipped / max(base_ticks, 1) + 0.02, figures
    assert late / max(ticks, 1) <= base_late / max(base_ticks, 1) + 0.10, figures


async def _jog(box: Sandbox, script: str) -> None:
    ws = await Socket.open(box)
    try:
        reply = await ws.call("printer.gcode.script", script=script)
        assert reply.get("result") == "ok", reply
    finally:
        await ws.close()


def test_moonraker_restarting_finds_the_printer_again(box: Sandbox) -> None:
    idle(box)
    box.stop_moonraker()
    assert tether(box)["state"] == "idle"  # tether does not care
    box.start_moonraker()
    assert box.query(webhooks="state")["webhooks"]["state"] == "ready"
    run(_jog(box, "G91\nG1 Y5 F3000\nG90"), timeout=30)


def test_tetherd_restarting_under_moonraker_is_found_again(box: Sandbox) -> None:
    idle(box)
    assert box.tetherd is not None
    assert box.tetherd.terminate() == []
    box.wait_klippy("disconnected", timeout=15)
    box.start_tetherd()
    box.wait_klippy("ready", timeout=30)
    assert box.query(print_stats="state")["print_stats"]["state"] == "standby"
    run(_jog(box, "G28"), timeout=30)

