"""The flight recorder's cost: printer9 --sim prints the vase at 250 Hz with the recorder and the live Foxglove
server (a client subscribed to every channel) on, and with both off, alternating in one run.

Per phase: the loop's p99 and max lateness and its skipped deadlines (the core's own figures), the CPU of tetherd
(where the recorder's thread and the live server run) and of the core, as shares of one core, and what the recording
grew by, as MB per hour of printing.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from tether.protocol.client import Client
from tether.protocol.connect import ConnectError

ROOT = Path(__file__).resolve().parents[1]
PERIOD_US = 4000.0


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


async def _live_client(port: int, stop: asyncio.Event, received: collections.Counter[str]) -> None:
    """Subscribe to every channel the server advertises; counts the messages received by topic."""
    import aiohttp

    topics: dict[int, str] = {}
    async with aiohttp.ClientSession() as session:
        for _ in range(50):
            with contextlib.suppress(aiohttp.ClientError):
                ws = await session.ws_connect(f"ws://127.0.0.1:{port}", protocols=("foxglove.sdk.v1",))
                break
            await asyncio.sleep(0.1)
        else:
            raise SystemExit(f"no Foxglove server on port {port}")
        subscribed: set[int] = set()
        async with ws:
            while not stop.is_set():
                with contextlib.suppress(TimeoutError):
                    frame = await ws.receive(timeout=0.2)
                    if frame.type == aiohttp.WSMsgType.TEXT:
                        message = json.loads(frame.data)
                        if message["op"] == "advertise":
                            new = [c["id"] for c in message["channels"] if c["id"] not in subscribed]
                            subscribed.update(new)
                            topics.update({c["id"]: c["topic"] for c in message["channels"]})
                            await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": [
                                {"id": c, "channelId": c} for c in new]}))
                    elif frame.type == aiohttp.WSMsgType.BINARY:
                        received[topics.get(struct.unpack_from("<I", frame.data, 1)[0], "?")] += 1


async def phase(on: bool, seconds: float, vase: Path) -> dict[str, Any]:
    folder = Path(tempfile.mkdtemp(prefix="tr", dir="/tmp"))
    port = _free_port()
    text = (ROOT / "examples" / "printer9.toml").read_text()
    text += f'\n[server]\nprogram_dirs = ["{vase.parent}"]\n\n[recorder]\nenabled = {str(on).lower()}\n'
    if on:
        text += f"\n[foxglove]\nenabled = true\nport = {port}\n"
    (folder / "t.toml").write_text(text)
    path = str(folder / "t.sock")
    log = (folder / "stderr.log").open("wb")
    process = subprocess.Popen([sys.executable, "-m", "tether.daemon.main", "--sim", "--config",
                                str(folder / "t.toml"), "--socket", path], stdout=log, stderr=log,
                               env={**os.environ, "STATE_DIRECTORY": str(folder)})
    try:
        for _ in range(300):
            with contextlib.suppress(OSError, ConnectError):
                client = await Client.connect(path)
                break
            await asyncio.sleep(0.1)
        else:
            raise SystemExit(f"tetherd did not come up: {(folder / 'stderr.log').read_text()}")
        stop = asyncio.Event()
        counts: collections.Counter[str] = collections.Counter()
        live = asyncio.ensure_future(_live_client(port, stop, counts)) if on else None
        await client.call("load", {"path": str(vase)}, timeout=120)
        await client.call("start")
        await asyncio.sleep(1.0)  # past the start of the print
        core = next(int(p) for p in os.listdir("/proc") if p.isdigit() and _is_core(int(p), process.pid))
        before = (await client.call("status"))["loop"]
        cpu0, core0, t0 = _cpu_s(process.pid), _cpu_s(core), time.monotonic()
        size0, counts0 = _recorded_bytes(folder), counts.copy()
        await asyncio.sleep(seconds)
        wall = time.monotonic() - t0
        tetherd_cpu, core_cpu = (_cpu_s(process.pid) - cpu0) / wall, (_cpu_s(core) - core0) / wall
        size = _recorded_bytes(folder) - size0
        received = counts - counts0
        loop = (await client.call("status"))["loop"]
        stop.set()
        if live is not None:
            await live
        if os.environ.get("BENCH_VERBOSE"):
            print({topic: round(n / wall) for topic, n in received.most_common()})
        await client.close()
        return {"on": on, "p99": loop["lateness_p99_us"] / PERIOD_US, "max": loop["lateness_max_us"] / PERIOD_US,
                "skipped": loop["skipped_ticks"] - before["skipped_ticks"], "tetherd": tetherd_cpu, "core": core_cpu,
                "mb_per_h": size / wall * 3600 / 1e6, "live": sum(received.values()) / wall}
    finally:
        process.terminate()
        process.wait(20)
        log.close()


def _is_core(pid: int, parent: int) -> bool:
    try:
        ppid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        return ppid == parent and b"tether.daemon.core" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except (OSError, ValueError):
        return False


def _recorded_bytes(folder: Path) -> int:
    """What the recording holds on disk now (the chunk being filled is not on disk yet)."""
    return sum(p.stat().st_size for p in (folder / "recordings").glob("*.mcap")) if (folder / "recordings").exists() \
        else 0


async def main(seconds: float, rounds: int) -> None:
    folder = Path(tempfile.mkdtemp(prefix="tv", dir="/tmp"))
    vase = folder / "vase.gcode"
    subprocess.run([sys.executable, str(ROOT / "examples" / "vase.py"), str(vase), "--height-mm", "80"], check=True)
    print(f"printer9 --sim, the vase at 250 Hz, {seconds:g} s a phase, off and on alternating ({rounds} each)")
    print(f"{'recorder + live':<17}{'p99':>6}{'max':>7}{'skipped':>9}{'tetherd CPU':>13}{'core CPU':>10}"
          f"{'MB/h':>8}{'live msg/s':>12}")
    rows = []
    for _ in range(rounds):
        for on in (False, True):
            row = await phase(on, seconds, vase)
            rows.append(row)
            print(f"{'on' if on else 'off':<17}{row['p99']:>5.0%}{row['max']:>7.0%}{row['skipped']:>9}"
                  f"{row['tetherd']:>12.1%}{row['core']:>10.1%}{row['mb_per_h']:>8.0f}{row['live']:>12.0f}")
    for on in (False, True):
        mine = [r for r in rows if r["on"] is on]
        print(f"mean {'on' if on else 'off':<12}{sum(r['p99'] for r in mine) / len(mine):>5.0%}"
              f"{sum(r['max'] for r in mine) / len(mine):>7.0%}{sum(r['skipped'] for r in mine) / len(mine):>9.0f}"
              f"{sum(r['tetherd'] for r in mine) / len(mine):>12.1%}{sum(r['core'] for r in mine) / len(mine):>10.1%}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=15.0, help="how long each phase prints")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--smoke", action="store_true", help="one short round: checks the benchmark runs")
    args = parser.parse_args()
    asyncio.run(main(2.0 if args.smoke else args.seconds, 1 if args.smoke else args.rounds))
