"""A main thread waiting on a future or a thread still runs a signal's handler promptly, whichever thread the kernel
gave the signal to (nlos_core.waiting)."""

from __future__ import annotations

import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from nlos_core.waiting import joined, result_of


class _SignalledError(Exception):
    pass


def _raise(signum: int, frame: object) -> None:
    raise _SignalledError(signal.Signals(signum).name)


@pytest.mark.skipif(not hasattr(signal, "pthread_kill"), reason="needs pthread_kill to aim a signal at a thread")
def test_a_signal_taken_by_another_thread_interrupts_the_wait() -> None:
    before = signal.signal(signal.SIGUSR1, _raise)
    gate = threading.Event()

    def aim_at_self() -> None:  # as when FFmpeg's or a decode thread takes the process's SIGTERM
        time.sleep(0.2)
        signal.pthread_kill(threading.get_ident(), signal.SIGUSR1)

    try:
        with ThreadPoolExecutor(max_workers=1) as pool:
            work = pool.submit(gate.wait, 10.0)  # a pass that would run on for 10 s
            threading.Thread(target=aim_at_self).start()
            started = time.monotonic()
            with pytest.raises(_SignalledError):
                result_of(work)
            waited = time.monotonic() - started
            gate.set()
    finally:
        signal.signal(signal.SIGUSR1, before)
    # A plain future.result() raised it only once the work was done (measured: 3.0 s into work of 3 s).
    assert waited < 2.0, waited


def test_the_result_and_the_error_of_the_work_come_back() -> None:
    with ThreadPoolExecutor(max_workers=1) as pool:
        assert result_of(pool.submit(lambda: 42), poll_s=0.01) == 42
        with pytest.raises(TimeoutError):  # the work's own TimeoutError is not taken for the wait's
            result_of(pool.submit(lambda: (_ for _ in ()).throw(TimeoutError("the work's own"))))


@pytest.mark.skipif(not hasattr(signal, "pthread_kill"), reason="needs pthread_kill to aim a signal at a thread")
def test_a_signal_taken_by_another_thread_interrupts_joining_a_thread() -> None:
    """As when a VideoWriter's encoder drains its queue while the main thread closes the file."""
    before = signal.signal(signal.SIGUSR1, _raise)
    gate = threading.Event()
    worker = threading.Thread(target=gate.wait, args=(10.0,))

    def aim_at_self() -> None:
        time.sleep(0.2)
        signal.pthread_kill(threading.get_ident(), signal.SIGUSR1)

    try:
        worker.start()
        threading.Thread(target=aim_at_self).start()
        started = time.monotonic()
        with pytest.raises(_SignalledError):
            joined(worker)
        waited = time.monotonic() - started
    finally:
        gate.set()
        worker.join(5.0)
        signal.signal(signal.SIGUSR1, before)
    assert waited < 2.0, waited
    done = threading.Thread(target=lambda: None)
    done.start()
    joined(done, poll_s=0.01)
    assert not done.is_alive()
