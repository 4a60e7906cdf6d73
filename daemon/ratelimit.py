"""A token bucket per connection: requests a second, or seconds of daemon time a second, after a burst.

A request is admitted while the bucket is in credit; what it really cost is charged when it is known (the time its
handler took is only known once it has run), so a bucket may go into debt and refuses until it has refilled.
"""

from __future__ import annotations

import time


class TokenBucket:
    def __init__(self, rate_per_s: float, burst: float) -> None:
        self.rate_per_s = rate_per_s
        self.burst = burst
        self._tokens = float(burst)
        self._at = time.monotonic()

    def _refill(self) -> None:
        now = time.monotonic()
        self._tokens = min(float(self.burst), self._tokens + (now - self._at) * self.rate_per_s)
        self._at = now

    def take(self) -> bool:
        """Spend one token; False when the bucket has less than one (the request is over the rate)."""
        self._refill()
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True

    def in_credit(self) -> bool:
        """Whether anything is left to spend (a request that will be charged afterwards may start)."""
        self._refill()
        return self._tokens > 0.0

    def charge(self, amount: float) -> None:
        """Spend ``amount`` after the fact, going into debt when there is not that much left."""
        self._refill()
        self._tokens -= amount
