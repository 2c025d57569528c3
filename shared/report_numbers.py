"""How the reports (the mission's, the decoder's, abl1's) print a score."""

from __future__ import annotations


def three_decimals(value: float | None) -> str:
    """A score as the reports print it; "-" where there is none (a step a run did not reach, an
    interval no window fell in)."""
    return "-" if value is None else f"{value:.3f}"
