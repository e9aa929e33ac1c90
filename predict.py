"""Detect objects and their distances in images or videos with a trained run.

    python predict.py --workdir RUN [--checkpoint best] INPUTS... --out DIR
                      [--score 0.3] [--nms-iou 0.5] [--max-detections 100] [--show-gt]
                      [--xla-scheduler ...] [--xla-ynnpack ...] [--compile-cache DIR|off]
"""

from distinajax.commands.predict import main

if __name__ == "__main__":
    raise SystemExit(main())
