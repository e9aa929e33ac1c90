"""`python -m distinajax.convert`: import PyTorch weights, export a run, fetch ImageNet
weights (the command line is distinajax.commands.convert)."""

from distinajax.commands.convert import main

if __name__ == "__main__":
    raise SystemExit(main())
