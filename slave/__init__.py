"""dsarsa: slave."""
