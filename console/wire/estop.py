"""The e-stop's own path: out the moment it is asked for, repeated until the slave shows ESTOP.

The first e-stop leaves on the caller's thread (the touch's), on a publisher of its own at the
highest priority, behind no queue, pool or pending request. A thread then repeats it every
`repeat_s` until the slave's status shows ESTOP (`confirm`), or gives up after `give_up_s` and says
so (`unconfirmed`). The slave obeys every copy, whatever its sequence number or arrival order.
"""

from __future__ import annotations

import threading
import time
from typing import Callable


class EStopPath:
    def __init__(self, put: Callable[[bytes], None], make: Callable[[], bytes], repeat_s: float = 0.02,
                 give_up_s: float = 2.0, clock=time.monotonic):
        self._put, self._make = put, make
        self.repeat_s, self.give_up_s = repeat_s, give_up_s
        self._clock = clock
        self._armed = threading.Event()  # an e-stop is out and not yet seen in the status
        self._seen = threading.Event()
        self._closed = False
        self._since = 0.0
        self.sent = 0  # copies put on the wire
        self.unconfirmed = False  # the last e-stop was never seen in the status within give_up_s
        self._thread = threading.Thread(target=self._repeat, name="estop-repeat", daemon=True)
        self._thread.start()

    def trigger(self) -> None:
        """Send the e-stop now, then keep repeating it until it is confirmed."""
        self._seen.clear()
        self.unconfirmed = False
        self._since = self._clock()
        self._put(self._make())
        self.sent += 1
        self._armed.set()

    def confirm(self) -> None:
        """The slave's status shows ESTOP (any thread)."""
        if self._armed.is_set():
            self._seen.set()

    @property
    def pending(self) -> bool:
        return self._armed.is_set()

    def _repeat(self) -> None:
        while True:
            self._armed.wait()
            while not self._closed and not self._seen.wait(self.repeat_s):
                if self._clock() - self._since > self.give_up_s:
                    self.unconfirmed = True
                    break
                self._put(self._make())
                self.sent += 1
            self._armed.clear()
            if self._closed:
                return

    def close(self) -> None:
        self._closed = True
        self._seen.set()
        self._armed.set()
        self._thread.join(timeout=1.0)
