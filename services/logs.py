"""Service logging: one greppable line per event, to stderr and optionally a file."""

from __future__ import annotations

import logging
from pathlib import Path

FORMAT = "%(asctime)s %(levelname)s %(name)s [%(process)d] %(message)s"


def setup_logging(level: str = "INFO", file: Path | None = None) -> None:
    handlers: list[logging.Handler] = [logging.StreamHandler()]
    if file is not None:
        file.parent.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.FileHandler(file))
    logging.basicConfig(level=level.upper(), format=FORMAT, handlers=handlers, force=True)


class RejectionLog:
    """Rejections logged at most once per reason per `interval_s`: the first of each
    interval with its detail, then, when the next one comes after the interval, how many
    were not logged. A flood of forged requests leaves a few lines a minute, not one each.

    What a line shows is ours or validated (reasons are our codes, worker ids come from
    key chunks checked by `proto.keys`); details are cut to 120 characters of plain
    ASCII (`_plain`)."""

    def __init__(self, logger: logging.Logger, interval_s: float = 10.0, clock=None):
        import time

        self.logger = logger
        self.interval_s = interval_s
        self.clock = clock or time.monotonic
        self._last: dict[str, float] = {}
        self._unlogged: dict[str, int] = {}

    def note(self, what: str, reason: str, detail: str = "") -> None:
        now = self.clock()
        last = self._last.get(reason)
        if last is not None and now - last < self.interval_s:
            self._unlogged[reason] = self._unlogged.get(reason, 0) + 1
            return
        self._last[reason] = now
        skipped = self._unlogged.pop(reason, 0)
        more = f" (and {skipped} more since the last line)" if skipped else ""
        self.logger.warning("rejected %s: %s %r%s", what, reason, _plain(detail), more)


def _plain(text: str, limit: int = 120) -> str:
    """`text` cut to `limit` characters, all but letters, digits and plain punctuation
    replaced by '?': a sender's bytes never reach the log as they are."""
    return "".join(
        c if c.isascii() and (c.isalnum() or c in " _-.:,=()[]'<>!/") else "?"
        for c in text.strip()[:limit]
    )
