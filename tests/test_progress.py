"""Long work reports progress in a log too: a line with the count, the rate and the time left."""

from __future__ import annotations

import io
import re

from app.progress import Progress, _duration


def test_without_a_terminal_progress_is_a_line_every_few_seconds() -> None:
    out = io.StringIO()  # not a terminal: tqdm would stay silent
    with Progress(10, "indexing", stream=out, every_s=0.0) as p:
        for _ in range(4):
            p.update(1)
    lines = out.getvalue().splitlines()
    assert len(lines) == 5  # one per update at every_s=0, and a last one
    assert re.fullmatch(r"indexing: 1/10 img \(10\.0 %\), [\d.]+ img/s, ETA \d+m\d\ds", lines[0]), lines[0]
    assert lines[-1].startswith("indexing: 4/10 img (40.0 %)")


def test_lines_are_spaced_and_resumed_runs_count_from_where_they_were() -> None:
    out = io.StringIO()
    p = Progress(100, "evaluating night", initial=40, stream=out, every_s=3600.0)
    for _ in range(10):
        p.update(1)
    assert out.getvalue() == ""  # within the interval: nothing yet
    p.close()
    assert out.getvalue().startswith("evaluating night: 50/100 img (50.0 %)")
    assert Progress(5, "x", enabled=False, stream=out).line().startswith("x: 0/5 img (0.0 %)")


def test_durations_read_as_minutes_or_hours() -> None:
    assert _duration(75) == "1m15s" and _duration(3725) == "1h02m" and _duration(0.4) == "0m00s"
