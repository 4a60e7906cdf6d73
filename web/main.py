"""``tether-web``: serve the live 3D view and machine panel of a running tetherd to browsers.

A separate process and a client of tetherd's socket, like tetherctl: a browser can slow down tether-web, never
the motion loop. Binds 127.0.0.1 unless ``--host`` says otherwise; read-only unless ``--control-token-file``
names the token a page must present for control (and tetherd itself must grant this process's user control).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import secrets
import signal
import sys
from pathlib import Path

from tether.protocol.client import client_socket_path
from tether.web.upstream import FRAME_HZ, Upstream

log = logging.getLogger("tether.web")

#: A shorter token is refused: it must not be guessable by a page that tries.
MIN_TOKEN_CHARS = 16


def read_token(path: Path) -> str:
    """The control token in a file (surrounding whitespace ignored); ValueError names what is wrong."""
    try:
        token = path.read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise ValueError(f"--control-token-file {path}: cannot read: {exc.strerror}") from None
    if len(token) < MIN_TOKEN_CHARS:
        raise ValueError(f"--control-token-file {path}: the token has {len(token)} characters, at least "
                         f"{MIN_TOKEN_CHARS} are needed (`tether-web --make-token` writes one)")
    return token


def make_token(path: Path) -> str:
    """Write a fresh random token to ``path`` (owner-only) and return it."""
    token = secrets.token_urlsafe(24)
    path.touch(mode=0o600, exist_ok=True)
    path.chmod(0o600)
    path.write_text(token + "\n", encoding="utf-8")
    return token


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tether-web", description=__doc__.splitlines()[0])
    p.add_argument("--socket", help="tetherd's socket (default: $TETHER_SOCKET, else the system or user socket)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8765, help="port (default 8765; 0 picks a free one)")
    p.add_argument("--control-token-file", type=Path,
                   help="give control to a page that presents the token in this file (default: read-only)")
    p.add_argument("--make-token", action="store_true",
                   help="write a new random token to --control-token-file first")
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="another origin allowed to open the WebSocket (e.g. behind a proxy); repeatable")
    p.add_argument("--fps", type=float, default=FRAME_HZ, help=f"most frames a second per browser ({FRAME_HZ:g})")
    p.add_argument("--url-file", type=Path, help="write the page's URL here once serving (for scripts)")
    p.add_argument("--log-level", default="INFO")
    return p


async def serve(args: argparse.Namespace, token: str | None) -> None:
    from aiohttp import web  # the `web` extra; main() has checked it is there

    from tether.web.app import WebConfig, make_app

    upstream = Upstream(args.socket or client_socket_path(), args.fps)
    config = WebConfig(args.host, token, frozenset(args.allow_origin))
    runner = web.AppRunner(make_app(upstream, config), access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, args.host, args.port)
    await site.start()
    config.port = int(runner.addresses[0][1])
    host = f"[{args.host}]" if ":" in args.host else args.host
    url = f"http://{host}:{config.port}/"
    if token is not None:
        url += f"#token={token}"
    log.info("serving %s for tetherd at %s (%s)", url.split("#")[0], upstream.socket_path,
             "control with the token" if token else "read-only")
    if args.url_file:
        args.url_file.write_text(url + "\n", encoding="utf-8")
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(signum, stop.set)
    try:
        await stop.wait()
    finally:
        await runner.cleanup()


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        import aiohttp  # noqa: F401
    except ImportError:
        print("tether-web needs aiohttp: install tether with its web extra (pip install 'tether[web]')",
              file=sys.stderr)
        return 2
    logging.basicConfig(level=args.log_level.upper(), format="tether-web %(levelname)s %(name)s: %(message)s")
    token = None
    if args.control_token_file is not None:
        try:
            token = make_token(args.control_token_file) if args.make_token else read_token(args.control_token_file)
        except (ValueError, OSError) as exc:
            print(f"tether-web: {exc}", file=sys.stderr)
            return 2
    elif args.make_token:
        print("tether-web: --make-token needs --control-token-file", file=sys.stderr)
        return 2
    if not 0.5 <= args.fps <= 60.0:
        print("tether-web: --fps must be between 0.5 and 60", file=sys.stderr)
        return 2
    try:
        asyncio.run(serve(args, token))
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        print(f"tether-web: cannot serve on {args.host}:{args.port}: {exc.strerror}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
