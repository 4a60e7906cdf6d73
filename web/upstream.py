"""tether-web's one connection to tetherd: it follows the telemetry, keeps the scene, and numbers frames.

One subscription serves every browser: tetherd sees a single client however many pages are open, so no browser
can add load to the motion loop. The link is retried for as long as tether-web runs; browsers are told when it
goes and comes back. Frames are built at most ``FRAME_HZ`` times a second and only when a sample arrived; each
frame is encoded once and handed to every viewer, which sends the newest one it has (latest wins).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tether.protocol.client import Client, ConnectError, ConnectionLost, ProtocolError, Subscription
from tether.protocol.errors import RpcError
from tether.web.controls import SPEED_FACTOR, disabled, forms, program_suffixes
from tether.web.programs import folders_of, list_programs
from tether.web.scene import Scene, scene_for

log = logging.getLogger(__name__)

#: The most frames a browser is sent a second (the issue's 30).
FRAME_HZ = 30.0
#: How long to wait between attempts to reach tetherd.
RETRY_S = 1.0
#: Every this many frames carries the scene's slow primitives (the path so far); the others leave them out, so
#: a long path costs its encoding and its bytes a few times a second, not thirty.
FULL_EVERY = 10
#: A call from a browser that tetherd has not answered in this time gets an error.
CALL_TIMEOUT_S = 10.0
#: Subscriptions the bridge itself holds: a browser may not open its own (their notifications have nowhere to go).
BRIDGE_ONLY = frozenset({"subscribe", "unsubscribe"})


class Upstream:
    def __init__(self, socket_path: str, frame_hz: float = FRAME_HZ) -> None:
        self.socket_path = socket_path
        self.frame_period_s = 1.0 / frame_hz
        self.client: Client | None = None
        self.link: dict[str, Any] = {"up": False, "reason": "connecting to tetherd"}
        self.access: dict[str, str] = {}  # method -> "read" or "control", from tetherd's schema
        self.methods: dict[str, dict[str, Any]] = {}  # tetherd's schema of each method
        self.program_folders: list[Path] = []
        self.scene: Scene = Scene()
        self.status: dict[str, Any] | None = None
        self.frame_no = 0
        self.frame: bytes = b"{}"
        self.scene_message: bytes = b"{}"
        self._dirty = True
        self._listeners: set[Callable[[], None]] = set()
        self._loaded_at: float | None = None

    # ----- viewers ---------------------------------------------------------------------------------------------

    def listen(self, wake: Callable[[], None]) -> None:
        self._listeners.add(wake)

    def unlisten(self, wake: Callable[[], None]) -> None:
        self._listeners.discard(wake)

    def _wake_all(self) -> None:
        for wake in list(self._listeners):
            wake()

    async def call(self, method: str, params: dict[str, Any]) -> dict[str, Any]:
        """A call on a browser's behalf (its access already checked)."""
        if self.client is None:
            raise RpcError(-32003, f"tetherd is not connected: {self.link['reason']}")
        try:
            return await self.client.call(method, params, timeout=CALL_TIMEOUT_S)
        except (ConnectionLost, ProtocolError, TimeoutError) as exc:
            raise RpcError(-32003, str(exc)) from None

    async def programs(self) -> dict[str, Any]:
        """The program files in tetherd's program folders that this machine's planner reads."""
        return await asyncio.to_thread(list_programs, self.program_folders, program_suffixes(self.scene.kind))

    # ----- the link --------------------------------------------------------------------------------------------

    async def run(self) -> None:
        """Follow tetherd until cancelled, reconnecting whenever the link drops."""
        framer = asyncio.create_task(self._frames(), name="tether-web frames")
        try:
            while True:
                try:
                    await self._follow()
                except ConnectError as exc:
                    self._set_link(False, f"cannot reach tetherd at {self.socket_path}: {exc.__cause__}")
                except (ConnectionLost, ProtocolError, RpcError, TimeoutError, OSError) as exc:
                    self._set_link(False, f"lost tetherd at {self.socket_path}: {exc}")
                finally:
                    await self._drop_client()
                await asyncio.sleep(RETRY_S)
        finally:
            framer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await framer

    async def _drop_client(self) -> None:
        client, self.client = self.client, None
        if client is not None:
            await client.close()

    async def _follow(self) -> None:
        self.client = client = await Client.connect(self.socket_path)
        schema = await client.call("schema")
        self.methods = schema["methods"]
        self.access = {name: spec["access"] for name, spec in self.methods.items()}
        while True:  # once per settings load: a reload may change the machine, so the scene and its topics
            await self._load_scene(client)
            topics = ["status", *self.scene.topics]
            try:
                subscription = await client.subscribe(topics, rate_hz=1.0 / self.frame_period_s)
            except RpcError as exc:
                log.warning("tetherd refused the scene's topics (%s); following status only", exc.message)
                subscription = await client.subscribe(["status"], rate_hz=1.0 / self.frame_period_s)
            self._set_link(True, None)
            log.info("following tetherd at %s (%s)", self.socket_path, ", ".join(subscription.topics))
            async with subscription:
                await self._take(subscription)

    async def _take(self, subscription: Subscription) -> None:
        """Samples into the scene until the settings change (return) or the link drops (raise)."""
        async for note in subscription:
            if note.topic == "status":
                self.status = note.sample
                if (note.sample.get("settings") or {}).get("loaded_at") != self._loaded_at:
                    return
            else:
                self.scene.update(note.topic, note.sample)
            self._dirty = True
        raise ConnectionLost("the subscription ended")

    async def _load_scene(self, client: Client) -> None:
        reply = await client.call("settings.get")
        status = await client.call("status")
        self._loaded_at = status["settings"]["loaded_at"]
        self.status = status
        self.program_folders = folders_of(reply)
        try:
            self.scene = scene_for(reply["settings"])
        except ValueError as exc:  # pydantic's ValidationError: settings of a planner this tether-web reads otherwise
            log.warning("cannot draw %s: %s", reply["settings"].get("planner", {}).get("kind"), exc)
            self.scene = Scene()
        kind = self.scene.kind
        lo, hi = self.scene.extent_mm()
        self.scene_message = _encode({"type": "scene", "kind": kind, "machine": status["machine"],
                                      "extent_mm": [lo, hi], "floor_mm": self.scene.floor_mm(),
                                      "access": self.access, "speed_factor": kind in SPEED_FACTOR,
                                      "forms": forms(kind, self.methods, self.scene.choices())})
        self._dirty = True
        self._wake_all()

    def _set_link(self, up: bool, reason: str | None) -> None:
        if self.link["up"] != up or self.link.get("reason") != reason:
            (log.info if up else log.warning)("tetherd link %s%s", "up" if up else "down", f": {reason}" if reason
                                              else "")
        self.link = {"up": up, "reason": reason}
        self._dirty = True

    async def _frames(self) -> None:
        """Number and encode a frame whenever something changed, at most once a frame period."""
        while True:
            if self._dirty:
                self._dirty = False
                number = self.frame_no + 1
                try:
                    frame = _encode(frame_of(self.scene, number, self.link, self.status))
                except (ValueError, TypeError, KeyError, IndexError):
                    log.exception("cannot build a frame of the %s scene", self.scene.kind)
                else:
                    self.frame_no = number
                    self.frame = frame
                    self._wake_all()
            await asyncio.sleep(self.frame_period_s)


def frame_of(scene: Scene, number: int, link: dict[str, Any], status: dict[str, Any] | None) -> dict[str, Any]:
    """Frame ``number``: the scene's primitives (the slow ones in every ``FULL_EVERY``-th only), what the camera and
    the panel need with them, the status, and the controls the status does not allow."""
    full = not number % FULL_EVERY
    primitives = scene.primitives()
    if not full:
        primitives = [p for p in primitives if p["id"] not in scene.slow]
    return {"type": "frame", "frame": number, "link": link, "status": status, "primitives": primitives, "full": full,
            "disabled": disabled(scene.kind, status) if status is not None else {}, **scene.view()}


def _encode(message: dict[str, Any]) -> bytes:
    return json.dumps(message, separators=(",", ":"), allow_nan=False).encode()
