"""tokensteer: launcher and command line."""
