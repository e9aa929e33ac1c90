"""`python -m distinajax.predict`: predict.py's command line (distinajax.commands.predict);
the file and video handling is distinajax.inference.media."""

if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # first: glibc reads its tunables at start-up
    from distinajax.commands.predict import main

    raise SystemExit(main())
