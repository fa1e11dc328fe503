"""tokensteer-plugin-keyboard."""
