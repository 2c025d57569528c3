"""A log that says a thing at most once a period, and how often it held back."""

from __future__ import annotations

import logging
import time

# A reason: a string, or (reason, source) for a reason limited per source (one robot's flood must
# not hide another's).
Reason = str | tuple[str, str]


class RateLimitedLog:
    """At most one line per reason every `period_s`, with how many were suppressed."""

    def __init__(self, logger: logging.Logger, period_s: float = 5.0, clock=time.monotonic, max_reasons: int = 1024):
        self._logger, self._period, self._clock = logger, period_s, clock
        # Bounded, as a reason per source is (a stream of new robot names must not grow it): the
        # one longest unsaid is dropped, and is said at once should it come back.
        self._max_reasons = max_reasons
        self._last: dict[Reason, tuple[float, int]] = {}

    def forget_source(self, source: str) -> None:
        """Drop the records of a source's reasons (their next lines are logged at once): for a
        source that is gone, so that the records stay as many as the sources kept."""
        for reason in [r for r in self._last if isinstance(r, tuple) and r[1] == source]:
            del self._last[reason]

    def info(self, reason: Reason, message: str) -> None:
        self._log(logging.INFO, reason, message, exc_info=False)

    def warning(self, reason: Reason, message: str) -> None:
        self._log(logging.WARNING, reason, message, exc_info=False)

    def exception(self, reason: Reason, message: str) -> None:
        """An error line with the traceback being handled."""
        self._log(logging.ERROR, reason, message, exc_info=True)

    def _log(self, level: int, reason: Reason, message: str, exc_info: bool) -> None:
        now = self._clock()
        last, suppressed = self._last.get(reason, (-1e18, 0))
        if now - last >= self._period:
            extra = f" ({suppressed} more suppressed)" if suppressed else ""
            self._logger.log(level, "%s%s", message, extra, exc_info=exc_info)
            self._last.pop(reason, None)  # re-inserted: the dict runs from longest to most recently said
            self._last[reason] = (now, 0)
            if len(self._last) > self._max_reasons:
                del self._last[next(iter(self._last))]
        else:
            self._last[reason] = (last, suppressed + 1)
