"""Progress of long jobs: the pipeline reports `Step`s; the CLI shows them as a bar (rich), as
text lines, as JSON lines for farm tools, or not at all; the studio keeps their messages."""

from __future__ import annotations

import json
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator

STYLES = ("auto", "bar", "lines", "json", "none")


@dataclass(frozen=True)
class Step:
    """`done` of `total` members through `stage` (sampling, faces, gallery, contact sheet, saved)."""

    stage: str
    done: int
    total: int
    message: str

    def __str__(self) -> str:
        return self.message


Progress = Callable[[Step], None]


def quiet(_step: Step) -> None:
    pass


class _Rate:
    """Members per second and seconds left within the current stage, timed from the previous
    step (where this stage began)."""

    def __init__(self):
        self.stage, self.started = None, time.perf_counter()
        self.last = self.started

    def __call__(self, step: Step) -> tuple[float | None, float | None]:
        now = time.perf_counter()
        if step.stage != self.stage:
            self.stage, self.started = step.stage, self.last
        self.last = now
        seconds = now - self.started
        if seconds <= 0 or step.done <= 0:
            return None, None
        rate = step.done / seconds
        return rate, max(step.total - step.done, 0) / rate


def _json_lines(step: Step, rate: _Rate) -> None:
    per_s, left_s = rate(step)
    print(json.dumps({"stage": step.stage, "done": step.done, "total": step.total, "unit": "members",
                      "rate_per_s": None if per_s is None else round(per_s, 1),
                      "eta_s": None if left_s is None else round(left_s, 1), "message": step.message}),
          file=sys.stderr, flush=True)


@contextmanager
def reporter(style: str) -> Iterator[Progress]:
    """A Progress for the command line (on stderr): `auto` is a bar on a terminal and text
    lines elsewhere (a log keeps every line; a bar would only redraw itself)."""
    if style not in STYLES:
        from crowdface.errors import CrowdfaceError
        raise CrowdfaceError(f"--progress must be one of {', '.join(STYLES)}, got {style!r}")
    if style == "auto":
        style = "bar" if sys.stderr.isatty() else "lines"
    if style == "none":
        yield quiet
    elif style == "lines":
        yield lambda step: print(step.message, file=sys.stderr, flush=True)
    elif style == "json":
        rate = _Rate()
        yield lambda step: _json_lines(step, rate)
    else:
        from rich.console import Console
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress as Bar, TaskProgressColumn, TextColumn,
                                   TimeRemainingColumn)

        columns = (TextColumn("{task.description:<14}"), BarColumn(), MofNCompleteColumn(), TaskProgressColumn(),
                   TextColumn("{task.fields[rate]}"), TimeRemainingColumn())
        with Bar(*columns, console=Console(stderr=True), transient=False) as bar:
            tasks: dict[str, int] = {}
            rate = _Rate()

            def show(step: Step) -> None:
                per_s, _left = rate(step)
                if step.stage not in tasks:
                    tasks[step.stage] = bar.add_task(step.stage, total=max(step.total, 1), rate="")
                bar.update(tasks[step.stage], completed=step.done, total=max(step.total, 1),
                           rate="" if per_s is None else f"{per_s:,.0f} members/s")
            yield show
