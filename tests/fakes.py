"""Test doubles more than one test module uses."""

from __future__ import annotations


class FakeClock:
    """A clock that moves 1 us per reading, plus jumps the test injects (``clock.t += ns``)."""

    def __init__(self):
        self.t = 0

    def __call__(self):
        self.t += 1000
        return self.t
