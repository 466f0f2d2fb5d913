"""A signal whose exception Python swallows (raised inside a ``__del__``) still stops the work at
the next unit: the interrupt is remembered, not only raised where it arrived."""

import gc
import os
import signal

import pytest

from sotif.interrupts import Terminated, raise_if_interrupted, signals_as_interrupts
from sotif.parallel import LocalExecutor


class SignalsWhenCollected:
    def __init__(self, signum: int):
        self.signum = signum

    def __del__(self):
        os.kill(os.getpid(), self.signum)   # its handler's exception is raised here, and dropped


def swallow(signum: int) -> None:
    SignalsWhenCollected(signum)
    gc.collect()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("signum, expected", [(signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, Terminated)])
def test_an_interrupt_swallowed_in_a_destructor_is_raised_at_the_next_unit(signum, expected):
    done = []
    with signals_as_interrupts():
        with pytest.raises(expected):
            for index, value in LocalExecutor().map(lambda item: item * 2, range(5)):
                done.append(value)
                if index == 1:
                    swallow(signum)
                    done.append("went on past the signal")
    assert done == [0, 2, "went on past the signal"]
    raise_if_interrupted()   # the block's end forgets it: the next command starts clean


def test_outside_the_block_nothing_is_remembered():
    raise_if_interrupted()
    with signals_as_interrupts():
        raise_if_interrupted()
