"""How a long job speaks: a bar in a terminal, else one :mod:`logging` line every ``every`` seconds and at the end.

E.g. ``train obs=all seed=0: 49152/200704 steps (24 %), 1.8e+03 steps/s, ETA 1 min 24 s; reward 5.75, n_p 61.5``."""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from collections.abc import Callable

def show_bar(setting) -> bool:
    """Whether a ``progress`` setting (``True``, ``False``, ``"auto"``: stderr a terminal, ``CI`` unset) shows a bar."""
    if isinstance(setting, bool):
        return setting
    if setting != "auto":
        raise ValueError(f"progress must be one of [true, false, 'auto'], got {setting!r}")
    if os.environ.get("CI", "").lower() not in ("", "0", "false"):
        return False
    return sys.stderr is not None and sys.stderr.isatty()


def check_every(every) -> float:
    """``every`` as float seconds, > 0 and finite."""
    if isinstance(every, bool) or not isinstance(every, (int, float)) or not (0 < every < math.inf):
        raise ValueError(f"progress_every must be a number of seconds > 0, got {every!r}")
    return float(every)


def duration(seconds: float) -> str:
    """``3725`` -> ``1 h 2 min``, ``84.2`` -> ``1 min 24 s``, ``7`` -> ``7 s``."""
    seconds = max(0, int(round(seconds)))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours} h {minutes} min"
    return f"{minutes} min {secs} s" if minutes else f"{secs} s"


class Progress:
    """Progress of ``total`` units: ``update(n, **metrics)`` adds ``n`` done, ``close()`` writes the last line."""

    def __init__(self, total: int, description: str, *, unit: str = "step", setting=True, every: float = 30.0,
                 initial: int = 0, logger: logging.Logger | None = None, clock: Callable[[], float] = time.monotonic):
        self.total, self.description, self.unit = int(total), description, unit
        self.done, self.started_at = int(initial), int(initial)
        self.every, self.logger, self.clock = check_every(every), logger or logging.getLogger("inspection"), clock
        self.metrics: dict[str, object] = {}
        self.start = self.last = clock()
        self.logged = None  # the count the last line showed
        self.bar = None
        if show_bar(setting):
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, initial=self.done, unit=unit, unit_scale=True, dynamic_ncols=True,
                            desc=description)

    def set_total(self, total: int) -> None:
        self.total = int(total)
        if self.bar is not None:
            self.bar.total = self.total

    def update(self, n: int = 1, **metrics) -> None:
        self.done += int(n)
        self.metrics.update(metrics)
        if self.bar is not None:
            self.bar.update(int(n))
            if metrics:
                self.bar.set_postfix({k: _short(v) for k, v in self.metrics.items()}, refresh=False)
            return
        now = self.clock()
        if now - self.last >= self.every:
            self.last, self.logged = now, self.done
            self.logger.info(self.line(now))

    def line(self, now: float | None = None) -> str:
        """The plain line: done/total, percent, rate, ETA, metrics."""
        now = self.clock() if now is None else now
        elapsed = max(now - self.start, 1e-9)
        rate = (self.done - self.started_at) / elapsed
        text = f"{self.description}: {self.done}/{self.total} {self.unit}s"
        if self.total > 0:
            text += f" ({100 * self.done / self.total:.0f} %)"
        text += f", {rate:.3g} {self.unit}s/s"
        left = self.total - self.done
        if left > 0 and rate > 0:
            text += f", ETA {duration(left / rate)}"
        elif left <= 0:
            text += f", took {duration(elapsed)}"
        if self.metrics:
            text += "; " + ", ".join(f"{k} {_short(v)}" for k, v in self.metrics.items())
        return text

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.logged != self.done:
            self.logged = self.done
            self.logger.info(self.line())


def _short(value) -> str:
    return f"{value:.3g}" if isinstance(value, float) else str(value)
