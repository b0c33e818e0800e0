"""What every service shares: error counting that never kills the service, and a stop signal."""

from __future__ import annotations

import asyncio
import logging
from collections import Counter
from collections.abc import Coroutine
from dataclasses import dataclass, field
from typing import Any

from common.bus import BusClosed, Sample, Subscription
from common.clock import Clock

log = logging.getLogger("hsurf")


@dataclass
class ErrorLog:
    """Counts bad input by kind and logs the first few of each kind with where it came from."""

    service: str
    counts: Counter[str] = field(default_factory=Counter)
    log_first: int = 5

    def record(self, kind: str, where: str, err: object) -> None:
        self.counts[kind] += 1
        if self.counts[kind] <= self.log_first:
            log.warning("%s: %s at %s: %s", self.service, kind, where, err)

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def next_sample(sub: Subscription, clock: Clock,
                deadline: float | None) -> Coroutine[Any, Any, Sample | None]:
    """Await it: the next sample, or None once simulated time reaches ``deadline``; BusClosed
    if closed. (A plain function returning the subscription's wait: one coroutine frame less
    per wait, the hottest path of a virtual-time run.)"""
    timeout = None if deadline is None else clock.loop_seconds(deadline - clock.now())
    return sub.get_timeout(timeout)


class Stopper:
    """Holds the subscriptions of a service so that ``stop()`` wakes every waiting loop at once."""

    def __init__(self) -> None:
        self.event = asyncio.Event()
        self._subs: list[Subscription] = []

    def track(self, sub: Subscription) -> Subscription:
        self._subs.append(sub)
        return sub

    def stop(self) -> None:
        self.event.set()
        for s in self._subs:
            s.close()

    @property
    def stopped(self) -> bool:
        return self.event.is_set()


__all__ = ["BusClosed", "ErrorLog", "Stopper", "next_sample"]
