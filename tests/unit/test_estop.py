"""The e-stop's own path: out at once on the caller's thread, repeated until confirmed, or said unconfirmed."""

import threading
import time

from console.wire.estop import EStopPath


def test_the_first_copy_leaves_on_the_callers_thread_and_repeats_stop_at_confirmation():
    sent: list[tuple[int, str]] = []
    path = EStopPath(lambda payload: sent.append((len(sent), threading.current_thread().name)), lambda: b"e",
                     repeat_s=0.01, give_up_s=5.0)
    try:
        path.trigger()
        assert sent[0] == (0, threading.current_thread().name), "sent before trigger() returned"
        deadline = time.monotonic() + 5.0
        while len(sent) < 4 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert len(sent) >= 4 and all(name == "estop-repeat" for _, name in sent[1:]), "repeated"
        path.confirm()  # the slave's status shows ESTOP
        deadline = time.monotonic() + 5.0
        while path.pending and time.monotonic() < deadline:
            time.sleep(0.005)
        n = len(sent)
        time.sleep(0.1)
        assert not path.pending and len(sent) == n and not path.unconfirmed
    finally:
        path.close()


def test_an_estop_never_confirmed_is_said_so_and_a_confirmation_before_it_counts_for_nothing():
    sent = []
    path = EStopPath(sent.append, lambda: b"e", repeat_s=0.01, give_up_s=0.1)
    try:
        path.confirm()  # a status from before any e-stop: nothing is armed, nothing is confirmed
        path.trigger()
        deadline = time.monotonic() + 5.0
        while path.pending and time.monotonic() < deadline:
            time.sleep(0.005)
        assert path.unconfirmed and len(sent) >= 3
    finally:
        path.close()
