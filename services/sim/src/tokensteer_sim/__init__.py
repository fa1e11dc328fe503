"""tokensteer-sim."""
