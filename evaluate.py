"""Evaluate a trained run with the paper's protocol and the NMS-free distance path.

    python evaluate.py --workdir RUN [--checkpoint best|latest|STEP] [--split test]
                       [--data ROOT] [--set section.key=value ...]
                       [--xla-scheduler ...] [--xla-ynnpack ...] [--compile-cache DIR|off]
"""

if __name__ == "__main__":
    from distinajax.memory import restart_with_hugepages

    restart_with_hugepages()  # first: glibc reads its tunables at start-up
    from distinajax.commands.evaluate import evaluate_main

    raise SystemExit(evaluate_main())
