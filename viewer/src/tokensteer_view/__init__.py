"""tokensteer-view: watch a deployment live in rerun (cameras, scene, intent, tokens, events)."""
