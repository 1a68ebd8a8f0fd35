"""dsarsa: common."""
