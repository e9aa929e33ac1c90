"""Train DistinaNet. `python train.py` runs the quickstart on generated scenes.

    python train.py [--config NAME|PATH] [--workdir DIR] [--set section.key=value ...]
                    [--data ROOT] [--resume] [--print-config] [--no-eval]
                    [--xla-scheduler ...] [--xla-ynnpack ...] [--compile-cache DIR|off]
"""

if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # first: glibc reads its tunables at start-up
    from distinajax.commands.train import train_main

    raise SystemExit(train_main())
