"""Where the driver's own time goes: seconds per activity (planning, submitting, verifying...),
summed over a run. Read by ``d2hc run``'s ``OUT/run.json`` and the scale benches."""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict


class DriverTimes:
    """Seconds the driver spent per activity; ``timed(name)`` adds a block's wall time."""

    def __init__(self):
        self.seconds: defaultdict[str, float] = defaultdict(float)

    @contextlib.contextmanager
    def timed(self, name: str):
        clock = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - clock

    def rounded(self) -> dict[str, float]:
        """{activity: seconds}, to the millisecond (JSON-friendly)."""
        return {name: round(s, 3) for name, s in sorted(self.seconds.items())}
