"""Train DistinaNet. `python train.py` runs the quickstart on generated scenes.

    python train.py [--config NAME|PATH] [--workdir DIR] [--set section.key=value ...]
                    [--data ROOT] [--resume] [--print-config] [--no-eval]
                    [--xla-scheduler ...] [--xla-ynnpack ...] [--compile-cache DIR|off]
"""

from distinajax.commands.train import train_main

if __name__ == "__main__":
    raise SystemExit(train_main())
