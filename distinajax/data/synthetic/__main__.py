"""python -m distinajax.data.synthetic: see `distinajax.data.synthetic.cli`."""

import sys

from distinajax.data.synthetic.cli import main

if __name__ == "__main__":
    sys.exit(main())
