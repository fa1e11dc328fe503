"""tokensteer-plugin-scripted."""
