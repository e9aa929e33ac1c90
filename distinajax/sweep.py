"""`python -m distinajax.sweep`: rerun a table of the paper (the command line is
distinajax.commands.sweep, the work distinajax.training.sweep)."""

if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # first: glibc reads its tunables at start-up
    from distinajax.commands.sweep import main

    raise SystemExit(main())
