"""Benchmark: request round trips and subscriptions on tetherd's socket while its loop runs at 500 Hz.

    .venv/bin/python -m bench.socket [--requests N] [--seconds S]

tetherd runs as its own process on the simulated 9-cable printer with a job running. In the same run a bare
asyncio Unix-socket echo server (one line in, one line out, in another process) is the peer: the round trip of
``ping`` and ``status`` is printed beside the echo's, both timed with the same bare client, and once more through
tether's own Client library. Then 50 clients subscribe to ``status`` at 50 Hz and the
loop's overruns during that time are counted.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

from bench.common import percentiles, run_uvloop
from tether.protocol.client import Client

ROOT = Path(__file__).resolve().parent.parent
ROUNDS = 8

ECHO_SERVER = textwrap.dedent("""
    import asyncio, sys, uvloop
    async def echo(reader, writer):
        while line := await reader.readline():
            writer.write(line)
    async def main():
        server = await asyncio.start_unix_server(echo, sys.argv[1])
        await server.serve_forever()
    uvloop.run(main())
""")


async def wait_for(path: str, process: subprocess.Popen[bytes]) -> None:
    for _ in range(300):
        if process.poll() is not None:
            raise SystemExit(f"{process.args} exited early")
        if os.path.exists(path):
            try:
                _, writer = await asyncio.open_unix_connection(path)
                writer.close()
                return
            except OSError:
                pass
        await asyncio.sleep(0.05)
    raise SystemExit(f"nothing answered on {path}")


async def raw_round_trips(path: str, method: str, n: int) -> np.ndarray:
    """The same bare client for both servers: one line out, one line back, so only the server differs."""
    reader, writer = await asyncio.open_unix_connection(path, limit=1 << 22)
    line = f'{{"jsonrpc":"2.0","id":1,"method":"{method}"}}\n'.encode()
    samples = np.empty(n, dtype=np.int64)
    for i in range(n):
        t0 = time.perf_counter_ns()
        writer.write(line)
        await reader.readline()
        samples[i] = time.perf_counter_ns() - t0
    writer.close()
    return samples


async def client_round_trips(client: Client, method: str, n: int) -> np.ndarray:
    samples = np.empty(n, dtype=np.int64)
    for i in range(n):
        t0 = time.perf_counter_ns()
        await client.call(method)
        samples[i] = time.perf_counter_ns() - t0
    return samples


async def subscribers(path: str, count: int, rate_hz: float, seconds: float) -> tuple[int, int, int]:
    """(samples received, samples reported missed, loop overruns during the run)."""
    clients = [await Client.connect(path) for _ in range(count)]
    probe = await Client.connect(path)
    before = (await probe.call("status"))["loop"]
    received = missed = 0

    async def follow(client: Client) -> None:
        nonlocal received, missed
        subscription = await client.subscribe(["status"], rate_hz)
        end = time.monotonic() + seconds
        async for note in subscription:
            received += 1
            missed += note.missed
            if time.monotonic() > end:
                break
        await subscription.close()

    await asyncio.gather(*(follow(c) for c in clients))
    after = (await probe.call("status"))["loop"]
    for c in [*clients, probe]:
        await c.close()
    overruns = (after["late_ticks"] - before["late_ticks"]) + (after["skipped_ticks"] - before["skipped_ticks"])
    return received, missed, overruns


async def main(requests: int, seconds: float) -> None:
    folder = tempfile.mkdtemp(prefix="tb", dir="/tmp")
    settings = Path(folder) / "printer.toml"
    # load reads programs from the settings file's folder by default: the vase below is written there.
    # 500 Hz needs the boards' UARTs at 230400 baud (at printer9's 115200 the relay's wire carries 274 Hz).
    text = (ROOT / "examples/printer9.toml").read_text().replace("rate_hz = 250", "rate_hz = 500")
    settings.write_text(text.replace("board_baud = [115200, 115200, 115200, 115200, 115200]",
                                     "board_baud = [230400, 230400, 230400, 230400, 230400]"))
    tether_path, echo_path = f"{folder}/t.sock", f"{folder}/e.sock"
    daemon = subprocess.Popen([sys.executable, "-m", "tether.daemon.main", "--sim", "--config", str(settings),
                               "--socket", tether_path], stderr=subprocess.DEVNULL,
                              env={**os.environ, "STATE_DIRECTORY": folder})  # its job journal stays here
    echo = subprocess.Popen([sys.executable, "-c", ECHO_SERVER, echo_path])
    # The clients yield the CPU to both servers, as a machine's UI yields to its motion daemon: on 2 cores a busy
    # client would otherwise measure the scheduler, not the servers.
    os.nice(10)
    try:
        await wait_for(tether_path, daemon)
        await wait_for(echo_path, echo)
        client = await Client.connect(tether_path)
        vase = Path(folder) / "vase.gcode"
        subprocess.run([sys.executable, str(ROOT / "examples/vase.py"), str(vase), "--height-mm", "30"], check=True)
        await client.call("load", {"path": str(vase)})
        await client.call("start")
        samples: dict[str, list[np.ndarray]] = {}
        for _ in range(ROUNDS):  # interleaved, so that both servers see the same noise
            for name, measure in (("echo server", raw_round_trips(echo_path, "ping", requests // ROUNDS)),
                                  ("tetherd ping", raw_round_trips(tether_path, "ping", requests // ROUNDS)),
                                  ("tetherd status", raw_round_trips(tether_path, "status", requests // ROUNDS // 4)),
                                  ("ping via Client", client_round_trips(client, "ping", requests // ROUNDS))):
                samples.setdefault(name, []).append(await measure)
        rows = [(name, np.concatenate(parts)) for name, parts in samples.items()]
        echo_p99 = percentiles(rows[0][1])[1]
        print(f"{'round trip':<16}{'p50':>9}{'p99':>9}{'max':>9}{'p99 vs echo':>13}   (loop at 500 Hz, job running)")
        for name, samples in rows:
            p50, p99, peak = percentiles(samples)
            print(f"{name:<16}{p50:>7.0f}us{p99:>7.0f}us{peak:>7.0f}us{p99 / echo_p99:>12.2f}x")
        loop = (await client.call("status"))["loop"]
        print(f"loop during requests: lateness p99 {loop['lateness_p99_us']:.0f} us, late {loop['late_ticks']}, "
              f"skipped {loop['skipped_ticks']}")
        received, missed, overruns = await subscribers(tether_path, 50, 50.0, seconds)
        expected = 50 * 50.0 * seconds
        print(f"50 subscribers at 50 Hz for {seconds:g} s: {received} samples ({received / expected:.0%} of "
              f"{expected:.0f}), {missed} coalesced, loop overruns during the run: {overruns}")
        await client.close()
    finally:
        daemon.terminate()
        echo.terminate()
        daemon.wait(10)
        echo.wait(10)


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--requests", type=int, default=4000)
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()
    run_uvloop(lambda: main(args.requests, args.seconds))
