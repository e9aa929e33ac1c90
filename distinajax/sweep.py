"""`python -m distinajax.sweep`: rerun a table of the paper (the command line is
distinajax.commands.sweep, the work distinajax.training.sweep)."""

from distinajax.commands.sweep import main

if __name__ == "__main__":
    raise SystemExit(main())
