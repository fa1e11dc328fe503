"""tokensteer-proto."""
