"""A distance loss equal to the configured Huber loss that also sleeps on the host every
step: slows a training subprocess down so a test can interrupt it mid-run, with no test
hook in the library (`--set loss.distance_loss=slow_loss:huber`, tests/ on PYTHONPATH)."""

import time

import jax

from distinajax.losses import huber_loss

SECONDS = 0.3


def huber(pred, target):
    jax.debug.callback(lambda: time.sleep(SECONDS))  # no operands: the numbers are unchanged
    return huber_loss(pred, target, delta=0.5)
