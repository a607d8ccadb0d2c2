"""Counts of skipped or repaired items (by reason), as every summary prints them."""

from __future__ import annotations


def format_counts(counts: dict[str, int]) -> str:
    """``reason n, reason n`` for the non-zero counts, sorted by reason; empty when nothing was skipped."""
    return ", ".join(f"{key} {value:,}" for key, value in sorted(counts.items()) if value)
