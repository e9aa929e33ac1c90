"""`python -m distinajax.predict`: predict.py's command line (distinajax.commands.predict);
the file and video handling is distinajax.inference.media."""

from distinajax.commands.predict import main

if __name__ == "__main__":
    raise SystemExit(main())
