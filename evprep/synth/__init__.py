"""Synthetic recordings in every raw layout evprep reads (tests, benchmarks and the quickstart)."""
