"""Detect objects and their distances in images or videos with a trained run.

    python predict.py --workdir RUN [--checkpoint best] INPUTS... --out DIR
                      [--score 0.3] [--nms-iou 0.5] [--max-detections 100] [--show-gt]
                      [--xla-scheduler ...] [--xla-ynnpack ...] [--compile-cache DIR|off]
"""

if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # first: glibc reads its tunables at start-up
    from distinajax.commands.predict import main

    raise SystemExit(main())
