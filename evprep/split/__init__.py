"""Stage 2: recordings → bins → geographic split → shard directory (DESIGN §5)."""
