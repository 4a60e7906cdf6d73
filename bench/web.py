"""Benchmark: what browsers cost tetherd through tether-web, against the same number of direct subscribers.

    .venv/bin/python -m bench.web [--viewers N] [--seconds S]

tetherd --sim runs the printer9 vase at 250 Hz. Three phases of S seconds each, in one run: nothing attached;
N direct subscribers to `status` and `print` at 30 Hz (the peer: pages that each talked to tetherd themselves);
tether-web with N WebSocket viewers reading its frames. For each: the loop's overruns (late plus skipped ticks),
tetherd's CPU (share of one core, from /proc), and what the clients received. Also the cost of one frame
(scene primitives plus status, encoded) against encoding the status alone.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import aiohttp

from tether.daemon.settings import load_settings
from tether.protocol.client import Client
from tether.web.scene import scene_for
from tether.web.upstream import FULL_EVERY, frame_of

ROOT = Path(__file__).resolve().parents[1]


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def loop_overruns(client: Client) -> int:
    loop = (await client.call("status"))["loop"]
    return int(loop["late_ticks"] + loop["skipped_ticks"])


async def direct(path: str, count: int, seconds: float) -> int:
    clients = [await Client.connect(path) for _ in range(count)]
    received = 0

    async def follow(client: Client) -> None:
        nonlocal received
        subscription = await client.subscribe(["status", "print"], 30.0)
        end = time.monotonic() + seconds
        async for _ in subscription:
            received += 1
            if time.monotonic() > end:
                break
        await subscription.close()

    await asyncio.gather(*(follow(c) for c in clients))
    for c in clients:
        await c.close()
    return received


async def through_web(url: str, count: int, seconds: float) -> tuple[int, int]:
    frames = skipped = 0
    origin = {"Origin": url.rstrip("/")}
    async with aiohttp.ClientSession() as session:
        async def view() -> None:
            nonlocal frames, skipped
            async with session.ws_connect(url + "ws", headers=origin) as ws:
                end = time.monotonic() + seconds
                last = 0
                while time.monotonic() < end:
                    message = json.loads((await ws.receive()).data)
                    if message.get("type") == "frame":
                        frames += 1
                        last = message["skipped"]
                skipped += last

        await asyncio.gather(*(view() for _ in range(count)))
    return frames, skipped


def frame_cost(rounds: int = 500) -> tuple[float, float, float]:
    """µs to build and encode a full printer frame, one without the slow primitives, and the status alone."""
    scene = scene_for(load_settings(ROOT / "examples" / "printer9.toml").model_dump(mode="json"))
    for i in range(3000):  # a trail well filled
        scene.update("print", {"effector_mm": [100.0 * (i % 50) / 50, 0.3 * i, 300.0 + i * 0.01], "e_mm": i * 0.1,
                               "tensions_n": [20.0 + i % 9] * 9})
    status = {"state": "running", "loop": {f"k{i}": 1.5 for i in range(12)},
              "axes": [{"name": f"cable{i}", "setpoint": 1800.0, "velocity": 1.0} for i in range(10)]}
    def timed(build: Callable[[], object]) -> float:
        start = time.perf_counter()
        for _ in range(rounds):
            json.dumps(build(), separators=(",", ":"))
        return (time.perf_counter() - start) / rounds * 1e6

    link = {"up": True, "reason": None}
    full = timed(lambda: frame_of(scene, FULL_EVERY, link, status))
    light = timed(lambda: frame_of(scene, 1, link, status))
    return full, light, timed(lambda: status)


async def main(viewers: int, seconds: float) -> None:
    folder = Path(tempfile.mkdtemp(prefix="tw", dir="/tmp"))
    settings = folder / "printer.toml"
    # No spin before each deadline: the loop's polling would otherwise fill the CPU figure whatever the clients do.
    text = (ROOT / "examples/printer9.toml").read_text().replace("rate_hz = 250", "rate_hz = 250\nspin_us = 0")
    settings.write_text(text + f'\n[server]\nprogram_dirs = ["{folder}"]\n')
    path = str(folder / "t.sock")
    daemon = subprocess.Popen([sys.executable, "-m", "tether.daemon.main", "--sim", "--config", str(settings),
                               "--socket", path], stderr=subprocess.DEVNULL, env={**os.environ,
                                                                                  "STATE_DIRECTORY": str(folder)})
    web: subprocess.Popen[bytes] | None = None
    try:
        for _ in range(100):
            if os.path.exists(path):
                break
            await asyncio.sleep(0.1)
        await asyncio.sleep(1.0)
        probe = await Client.connect(path)
        subprocess.run([sys.executable, str(ROOT / "examples/vase.py"), str(folder / "vase.gcode"), "--height-mm",
                        "60"], check=True)
        await probe.call("load", {"path": str(folder / "vase.gcode")}, timeout=60.0)
        await probe.call("start")
        web = subprocess.Popen([sys.executable, "-m", "tether.web.main", "--socket", path, "--port", "0",
                                "--url-file", str(folder / "url")], stderr=subprocess.DEVNULL)
        while not (folder / "url").exists() or not (folder / "url").read_text().strip():
            await asyncio.sleep(0.1)
        url = (folder / "url").read_text().strip()
        print(f"{'attached':<28}{'overruns':>9}{'tetherd cpu':>13}{'received/s':>12}   (printer9 vase, 250 Hz, "
              f"no spin, {seconds:g} s each)")
        rows: dict[str, float] = {}
        for name in ("nothing (tether-web idle)", f"{viewers} direct subscribers", f"tether-web, {viewers} pages"):
            before_cpu, before_over, t0 = cpu_s(daemon.pid), await loop_overruns(probe), time.monotonic()
            if name.startswith("nothing"):
                await asyncio.sleep(seconds)
                received, extra = 0, ""
            elif "direct" in name:
                received, extra = await direct(path, viewers, seconds), ""
            else:
                received, skipped = await through_web(url, viewers, seconds)
                extra = f"   frames skipped: {skipped}"
            wall = time.monotonic() - t0
            cpu = (cpu_s(daemon.pid) - before_cpu) / wall
            rows[name] = cpu
            print(f"{name:<28}{await loop_overruns(probe) - before_over:>9}{cpu:>12.0%}{received / wall:>12.0f}"
                  f"{extra}")
        names = list(rows)
        print(f"{'':<28}tetherd cpu: tether-web / direct = {rows[names[2]] / rows[names[1]]:.2f}x")
        await probe.close()
    finally:
        if web is not None:
            web.terminate()
            web.wait()
        daemon.terminate()
        daemon.wait()
    full, light, status = frame_cost()
    mix = (full + (FULL_EVERY - 1) * light) / FULL_EVERY
    print(f"printer frame, encoded: full (3,000-point path) {full:.0f} us, without the path {light:.0f} us, status "
          f"alone {status:.0f} us; one full in {FULL_EVERY} at 30 frames/s: {mix * 30 / 1e4:.1f}% of a core, "
          "in tether-web")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--viewers", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=8.0)
    args = parser.parse_args()
    asyncio.run(main(args.viewers, args.seconds))
