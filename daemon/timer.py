"""Wake the event loop at an absolute CLOCK_MONOTONIC deadline, to the microsecond where the platform allows.

asyncio and uvloop timers round to whole milliseconds, which is most of a period at 1 kHz. On Linux a timerfd
armed with an absolute deadline makes epoll return at the deadline itself, so `make_waker` registers one with
``loop.add_reader``. Elsewhere it falls back to ``loop.call_at`` and says so once.
"""

from __future__ import annotations

import asyncio
import ctypes
import errno
import logging
import math
import os
import sys
import time
from collections.abc import Callable
from typing import Protocol

logger = logging.getLogger(__name__)

_TFD_TIMER_ABSTIME = 1
_NS_PER_S = 1_000_000_000
_NS_PER_MS = 1_000_000


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


class TimerFd:
    """A one-shot, non-blocking Linux timerfd on CLOCK_MONOTONIC (the clock of ``time.monotonic_ns``).

    Raises OSError when the platform has no timerfd.
    """

    def __init__(self) -> None:
        if not sys.platform.startswith("linux"):
            raise OSError(errno.ENOSYS, "timerfd is Linux-only")
        libc = ctypes.CDLL(None, use_errno=True)
        create = libc.timerfd_create
        create.argtypes = [ctypes.c_int, ctypes.c_int]
        create.restype = ctypes.c_int
        self._settime = libc.timerfd_settime
        self._settime.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Itimerspec), ctypes.c_void_p]
        self._settime.restype = ctypes.c_int
        # TFD_NONBLOCK and TFD_CLOEXEC are defined as the architecture's O_NONBLOCK and O_CLOEXEC.
        fd = int(create(time.CLOCK_MONOTONIC, os.O_NONBLOCK | os.O_CLOEXEC))
        if fd < 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_create: {os.strerror(err)}")
        self._fd = fd
        # Preallocated so that arming (once a tick) allocates nothing; it_interval stays 0 (one-shot).
        self._spec = _Itimerspec()
        self._spec_ref = ctypes.byref(self._spec)

    def fileno(self) -> int:
        return self._fd

    def arm_at(self, deadline_ns: int) -> None:
        """Expire once at `deadline_ns` on CLOCK_MONOTONIC; a deadline already passed expires at once."""
        # An all-zero it_value would disarm the timer instead; deadline 0 is long past either way.
        deadline_ns = max(deadline_ns, 1)
        value = self._spec.it_value
        value.tv_sec, value.tv_nsec = divmod(deadline_ns, _NS_PER_S)
        if self._settime(self._fd, _TFD_TIMER_ABSTIME, self._spec_ref, None) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_settime: {os.strerror(err)}")

    def read_expirations(self) -> int:
        """Expirations since the last read or arm; 0 when the timer has not expired."""
        try:
            data = os.read(self._fd, 8)
        except BlockingIOError:
            return 0
        return int.from_bytes(data, sys.byteorder)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class Waker(Protocol):
    """Calls its callback once, on the event loop, at or after the deadline of the latest `arm_at`."""

    def arm_at(self, deadline_ns: int) -> None: ...

    def close(self) -> None: ...


class TimerFdWaker:
    """A TimerFd watched by the event loop's epoll: the callback runs within microseconds of the deadline."""

    def __init__(self, loop: asyncio.AbstractEventLoop, callback: Callable[[], None]) -> None:
        self._timer = TimerFd()
        self._loop = loop
        self._callback = callback
        try:
            loop.add_reader(self._timer.fileno(), self._on_readable)
        except BaseException:
            self._timer.close()
            raise

    def _on_readable(self) -> None:
        if self._timer.read_expirations():
            self._callback()

    def arm_at(self, deadline_ns: int) -> None:
        self._timer.arm_at(deadline_ns)

    def close(self) -> None:
        self._loop.remove_reader(self._timer.fileno())
        self._timer.close()


class CallAtWaker:
    """The portable fallback on ``loop.call_at``: whole-millisecond timers, so up to ~1 ms late."""

    def __init__(self, loop: asyncio.AbstractEventLoop, callback: Callable[[], None]) -> None:
        self._loop = loop
        self._callback = callback
        self._deadline_ns = 0
        self._handle: asyncio.TimerHandle | None = None

    def arm_at(self, deadline_ns: int) -> None:
        self._deadline_ns = deadline_ns
        if self._handle is not None:
            self._handle.cancel()
        # loop.time() is not time.monotonic_ns() on every loop (uvloop's counts cached milliseconds), so
        # convert through the remaining delay. Rounding it up to whole milliseconds keeps the loop's own
        # rounding from firing early, which would otherwise need a re-arm for a few hundred microseconds.
        delay_ms = math.ceil(max(deadline_ns - time.monotonic_ns(), 0) / _NS_PER_MS)
        self._handle = self._loop.call_at(self._loop.time() + delay_ms / 1000, self._on_timer)

    def _on_timer(self) -> None:
        self._handle = None
        if time.monotonic_ns() < self._deadline_ns:
            self.arm_at(self._deadline_ns)
        else:
            self._callback()

    def close(self) -> None:
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None


_fallback_warned = False


def make_waker(loop: asyncio.AbstractEventLoop, callback: Callable[[], None]) -> Waker:
    """A TimerFdWaker where the platform and event loop allow one, else a CallAtWaker (warned about once)."""
    global _fallback_warned
    try:
        return TimerFdWaker(loop, callback)
    except (OSError, AttributeError, NotImplementedError) as exc:
        # AttributeError: a libc without timerfd_*; NotImplementedError: an event loop without add_reader.
        if not _fallback_warned:
            _fallback_warned = True
            logger.warning("no timerfd (%s): the motion loop falls back to loop.call_at (~1 ms jitter)", exc)
        return CallAtWaker(loop, callback)
