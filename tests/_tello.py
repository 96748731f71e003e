"""The Tello UDP ports (8889, 8890, 11111) are fixed by djitellopy: tests that use them take one lock file,
so two pytest processes never fight over them, and skip when another program holds them."""

import fcntl
import socket
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

LOCK_PATH = Path("/tmp/ciuav-tello-udp-ports.lock")


def port_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


@contextmanager
def tello_ports(wait_s: float = 20.0):
    import djitellopy.tello as dt

    with open(LOCK_PATH, "w") as lock:
        end = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > end:
                    pytest.skip("another test process holds the Tello UDP ports")
                time.sleep(0.2)
        if not dt.threads_initialized and not (port_free(8889) and port_free(8890)):
            pytest.skip("UDP port 8889 or 8890 is busy (another Tello program?)")
        yield
