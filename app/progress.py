"""Progress of long work: a bar on a terminal, and a plain line every few seconds anywhere else (a log).

tqdm alone turns itself off without a terminal (or, forced on, fills a log with carriage returns), so a
build running under a container or CI would say nothing for minutes.
"""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import TextIO

from tqdm import tqdm

#: Seconds between two progress lines in a log.
LOG_EVERY_S = 5.0


def _duration(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Progress:
    """``with Progress(total, "indexing") as p: p.update(n)``: a tqdm bar on a terminal; elsewhere a line
    ``indexing: 120/406 img (29.6 %), 1.9 img/s, ETA 2m31s`` every ``every_s`` seconds and at the end."""

    def __init__(
        self,
        total: int,
        desc: str,
        unit: str = "img",
        initial: int = 0,
        enabled: bool = True,
        stream: TextIO | None = None,
        every_s: float = LOG_EVERY_S,
    ) -> None:
        self.total, self.desc, self.unit, self.done = total, desc, unit, initial
        self.stream = stream or sys.stderr
        self.every_s = every_s
        self.enabled = enabled
        tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar = (
            tqdm(total=total, initial=initial, desc=desc, unit=unit, file=self.stream) if enabled and tty else None
        )
        self._start = time.monotonic()
        self._first = initial
        self._last_line = self._start

    def update(self, n: int = 1) -> None:
        self.done += n
        if self._bar is not None:
            self._bar.update(n)
        elif self.enabled and time.monotonic() - self._last_line >= self.every_s:
            self._line()

    def line(self) -> str:
        """The progress as one line of text."""
        elapsed = max(time.monotonic() - self._start, 1e-9)
        rate = (self.done - self._first) / elapsed
        share = 100.0 * self.done / self.total if self.total else 100.0
        eta = f", ETA {_duration((self.total - self.done) / rate)}" if rate > 0 and self.done < self.total else ""
        return f"{self.desc}: {self.done}/{self.total} {self.unit} ({share:.1f} %), {rate:.2f} {self.unit}/s{eta}"

    def _line(self) -> None:
        self._last_line = time.monotonic()
        print(self.line(), file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self.enabled:
            self._line()

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
