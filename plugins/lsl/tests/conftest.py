"""Every LSL use of this test run stays on loopback, in a session of its own (set before liblsl starts)."""

from tokensteer_plugin_lsl import loopback

loopback.isolate()
