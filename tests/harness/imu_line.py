"""Waiting on the simulated IMU's pty: has the reader taken everything the device sent?

Tests that compare what was recorded with what the device wrote must stop the reader only once it
has read the last byte; a fixed sleep after pausing the device is too short on a busy machine.
"""

from __future__ import annotations

import fcntl
import os
import struct
import termios

from .timing import wait_for


def unread_on_the_line(link) -> int:
    """Bytes the device has put on the pty at `link` that its reader has not taken yet."""
    fd = os.open(link, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
    try:
        return struct.unpack("i", fcntl.ioctl(fd, termios.FIONREAD, b"\0\0\0\0"))[0]
    finally:
        os.close(fd)


def pause_and_wait_until_read(sim, seconds: float = 0.5) -> None:
    """Silence the simulated device, then wait until its reader has read every byte it sent: the
    device wrote nothing since the previous poll and nothing is left in the pty."""
    sim.pause()
    seen = [-1]

    def drained() -> bool:
        quiet = sim.frames_written == seen[0]
        seen[0] = sim.frames_written
        return quiet and unread_on_the_line(sim.link) == 0

    wait_for(drained, seconds, "the reader to take every byte the simulated IMU sent", interval=0.05)
