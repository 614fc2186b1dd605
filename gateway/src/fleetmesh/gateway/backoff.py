"""Exponential backoff with jitter: the one implementation every reconnect and restart uses."""

from __future__ import annotations

import asyncio
import random

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["Backoff", "BackoffConfig"]


class BackoffConfig(BaseModel):
    """Retry pacing: ``initial * factor**n``, capped at ``maximum``, each delay jittered by +-``jitter``."""

    model_config = ConfigDict(extra="forbid")

    initial: float = Field(0.5, gt=0, description="First delay, seconds.")
    maximum: float = Field(30.0, gt=0, description="Longest delay, seconds.")
    factor: float = Field(2.0, ge=1, description="Growth per failure.")
    jitter: float = Field(0.2, ge=0, le=1, description="Relative random spread of each delay.")

    @model_validator(mode="after")
    def _order(self) -> BackoffConfig:
        if self.maximum < self.initial:
            raise ValueError("maximum must be at least initial")
        return self


class Backoff:
    """Delays for successive failures; :meth:`reset` after a success."""

    def __init__(self, config: BackoffConfig | None = None, rng: random.Random | None = None):
        self.config = config or BackoffConfig()
        self.failures = 0
        self._rng = rng or random.Random()

    def next_delay(self) -> float:
        """The delay before the next attempt; counts one failure."""
        c = self.config
        base = min(c.maximum, c.initial * (c.factor**self.failures))
        self.failures += 1
        spread = base * c.jitter
        return max(0.0, base + self._rng.uniform(-spread, spread))

    async def wait(self) -> float:
        """Sleep for :meth:`next_delay` and return how long."""
        delay = self.next_delay()
        await asyncio.sleep(delay)
        return delay

    def reset(self) -> None:
        """Forget the failures: the next delay is ``initial`` again."""
        self.failures = 0
