"""rest egress for platforms (being written)."""
