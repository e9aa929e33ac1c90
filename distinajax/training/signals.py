"""Stopping a training cleanly on a signal: Ctrl-C (SIGINT) or SIGTERM (`kill`, a job
scheduler's preemption) finishes the current step, saves a checkpoint there and ends with
one line saying how to resume; a second signal stops at once."""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from pathlib import Path

from distinajax.errors import Terminated


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM: the loop stopped after a step, saved a checkpoint there and ends
    cleanly, with exit code 128 + the signal's number (130, 143)."""

    def __init__(self, step: int, workdir: Path, saved: bool, signum: int = signal.SIGINT):
        self.step, self.workdir, self.saved = step, workdir, saved
        self.exit_code = 128 + int(signum)
        where = f"checkpoint saved at step {step}" if saved else f"stopped at step {step}"
        super().__init__(f"interrupted ({signal.Signals(signum).name}): {where} in {workdir}; "
                         f"continue with: python train.py --workdir {workdir} --resume")


class StopSignals:
    """The first SIGINT (Ctrl-C) or SIGTERM (`kill`, a scheduler's preemption) asks the loop
    to stop after the current step and save; a second one interrupts at once. Only in the
    main thread, where Python delivers signals."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, log: Callable[[str], None]):
        self.set, self.signum, self._log, self._old = False, None, log, {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def _handle(self, signum, frame) -> None:
        if self.set:  # the second one: at once, with the signal's exit code (130 / 143)
            raise Terminated("terminated (SIGTERM)") if signum == signal.SIGTERM \
                else KeyboardInterrupt
        self.set, self.signum = True, signum
        again = "Ctrl-C" if signum == signal.SIGINT else "the signal"
        self._log(f"\n{signal.Signals(signum).name}: stopping after this step and saving a "
                  f"checkpoint ({again} again to stop at once)")

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old = {}
