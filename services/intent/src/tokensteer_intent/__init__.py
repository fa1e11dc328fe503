"""tokensteer-intent."""
