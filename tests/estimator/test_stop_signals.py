"""estimator.stop_signals: handlers hold for their block only, SIGTERM unwinds once."""

from __future__ import annotations

import signal
import threading

import pytest

from estimator.stop_signals import Stopped, exit_code, handled, sigterm_raises_stopped


def test_a_handler_holds_for_its_block_and_the_previous_ones_come_back() -> None:
    """Inside `handled` both stop signals reach the handler; after it, the handlers in place
    before are back (the default one for a handler Python did not install)."""
    seen: list[int] = []
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with handled(lambda signum, _frame: seen.append(signum)):
        signal.raise_signal(signal.SIGINT)
        signal.raise_signal(signal.SIGTERM)
    assert seen == [signal.SIGINT, signal.SIGTERM]
    assert {s: signal.getsignal(s) for s in before} == before


def test_off_the_main_thread_nothing_is_installed() -> None:
    """In another thread (where signal.signal raises) `handled` changes nothing."""
    before = signal.getsignal(signal.SIGTERM)
    during: list[object] = []

    def body() -> None:
        with handled(lambda *_: None):
            during.append(signal.getsignal(signal.SIGTERM))

    worker = threading.Thread(target=body)
    worker.start()
    worker.join()
    assert during == [before]


def test_sigterm_raises_stopped_once_and_exits_143() -> None:
    """The first SIGTERM raises Stopped (exit code 143); a second one during the unwinding
    is ignored; the caller's handler is back after the block."""
    before = signal.getsignal(signal.SIGTERM)
    with sigterm_raises_stopped():
        with pytest.raises(Stopped) as stop:
            signal.raise_signal(signal.SIGTERM)
        signal.raise_signal(signal.SIGTERM)  # ignored: would kill pytest otherwise
    assert exit_code(stop.value.signum) == 143 and str(stop.value) == "SIGTERM"
    assert signal.getsignal(signal.SIGTERM) is before
