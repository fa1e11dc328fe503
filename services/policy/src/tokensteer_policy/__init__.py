"""tokensteer-policy."""
