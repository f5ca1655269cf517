"""Per-worker request rate limits: a token bucket per sender, bounded in memory."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable


class RateLimiter:
    """Up to `burst` requests at once per sender, refilled at `rate_per_s`. Remembers at
    most `max_senders` senders (the least recently seen are forgotten first), so minting
    ids costs the learner no memory."""

    def __init__(
        self,
        rate_per_s: float,
        burst: float,
        clock: Callable[[], float],
        max_senders: int = 10_000,
    ):
        self.rate_per_s = rate_per_s
        self.burst = burst
        self.clock = clock
        self.max_senders = max_senders
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()

    def allow(self, sender: str) -> bool:
        now = self.clock()
        tokens, last = self._buckets.pop(sender, (self.burst, now))
        tokens = min(self.burst, tokens + (now - last) * self.rate_per_s)
        allowed = tokens >= 1.0
        self._buckets[sender] = (tokens - 1.0 if allowed else tokens, now)
        while len(self._buckets) > self.max_senders:
            self._buckets.popitem(last=False)
        return allowed
