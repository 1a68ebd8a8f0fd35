"""dsarsa: envsvc."""
