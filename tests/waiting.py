"""Bounded waits on a condition, shared by the tests that drive real processes."""
import time


def wait_for(condition, timeout_s: float, what: str, poll_s: float = 0.02):
    """Poll ``condition()`` until it is truthy and return its value; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)   # the polling interval of a bounded wait, not a stand-in for a condition
