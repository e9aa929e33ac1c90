"""`python -m distinajax.data.synthetic`: the command line is distinajax.commands.synthetic
(this entry point imports that top layer, and nothing imports it)."""

import sys

from distinajax.commands.synthetic import main

if __name__ == "__main__":
    sys.exit(main())
