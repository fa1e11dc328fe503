"""`python -m tokensteer_intent`: run the intent service until SIGTERM/SIGINT.

Choose plugins with `TOKENSTEER_INTENT_PLUGINS=keyboard` (comma list, `all`, `none`), give them
options with `TOKENSTEER_PLUGIN_OPTIONS__<PLUGIN>__<OPTION>=value`. See docs/intent.md.
"""

from .service import main

if __name__ == "__main__":
    raise SystemExit(main())
