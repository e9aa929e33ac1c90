"""Evaluate a trained run with the paper's protocol and the NMS-free distance path.

    python evaluate.py --workdir RUN [--checkpoint best|latest|STEP] [--split test]
                       [--data ROOT] [--set section.key=value ...]
                       [--xla-scheduler ...] [--xla-ynnpack ...] [--compile-cache DIR|off]
"""

from distinajax.commands.evaluate import evaluate_main

if __name__ == "__main__":
    raise SystemExit(evaluate_main())
