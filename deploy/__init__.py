"""dsarsa: deploy."""
