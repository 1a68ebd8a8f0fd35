"""dsarsa: master."""
