"""`python -m distinajax.data check|split|anchors ...`: the command line is
distinajax.commands.data (this entry point imports that top layer, and nothing imports it)."""

import sys

from distinajax.commands.data import main

if __name__ == "__main__":
    sys.exit(main())
