"""tokensteer-plugin-neural-replay."""
