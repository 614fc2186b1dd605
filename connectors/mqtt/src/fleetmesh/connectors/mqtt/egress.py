"""mqtt egress for platforms (being written)."""
