"""Counts of skipped or repaired items (by reason), as every summary prints them."""

from __future__ import annotations


def format_counts(counts: dict[str, int]) -> str:
    """``reason n, reason n`` for the non-zero counts, sorted by reason; empty when nothing was skipped."""
    return ", ".join(f"{key} {value:,}" for key, value in sorted(counts.items()) if value)


def written_lines(output: object, details: list[str], counts: dict[str, int]) -> list[str]:
    """A command's summary: ``wrote OUTPUT``, its detail lines, and the skipped or repaired items if any."""
    lines = [f"wrote {output}", *details]
    if skipped := format_counts(counts):
        lines.append("  skipped or repaired: " + skipped)
    return lines
