"""
Serial ports for the robot's end, all non-blocking.

A pty pair (the emulator's stand-in for the radio's serial leg), a raw file
descriptor, and a pyserial port.
"""

import errno
import os
import tty
from typing import Optional

import serial

#: Bytes read per call at most.
_READ_MAX = 4096


class FdPort:
    """
    A non-blocking file descriptor as the emulator's port (e.g. the master end of a pty).

    ``read()`` returns what is there (b'' if nothing), ``write()`` writes what fits and
    returns the count.  A pty master reads EIO while no slave is open; that is "nobody
    connected", not an error, and reads as b''.

    :param fd: the descriptor (made non-blocking; closed by :meth:`close`).
    :param name: for messages.
    """

    def __init__(self, fd: int, name: str):
        os.set_blocking(fd, False)
        self.fd = fd
        self.name = name

    def read(self) -> bytes:
        """Return the bytes available now (at most 4096)."""
        try:
            return os.read(self.fd, _READ_MAX)
        except BlockingIOError:
            return b''
        except OSError as err:
            if err.errno == errno.EIO:
                return b''
            raise

    def write(self, data: bytes) -> int:
        """Write what the descriptor takes now; return the number of bytes written."""
        try:
            return os.write(self.fd, data)
        except BlockingIOError:
            return 0

    def close(self) -> None:
        """Close the descriptor (idempotent)."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class PtyLink:
    """
    A pseudo-terminal pair whose slave is reached through a symlink, the emulator on the master.

    The slave is put in raw mode (no echo, no line editing, bytes unchanged) and kept open
    here, so the settings stay and the master does not read EIO while the bridge is
    away.  :meth:`close` closes both ends: to the bridge that is a cable pulled out (its
    reads and writes fail); a new ``PtyLink`` on the same link path is the cable plugged
    back in (on a new ``/dev/pts/N``, which the link follows, as udev's by-id links do).

    :param link: path of the symlink to create or replace (atomically), or None.
    """

    def __init__(self, link: Optional[str] = None):
        master, slave = os.openpty()
        tty.setraw(slave)
        self.slave_name = os.ttyname(slave)
        self._slave = slave
        self.link = link
        if link is not None:
            temporary = '{}.{}.tmp'.format(link, os.getpid())
            if os.path.lexists(temporary):
                os.unlink(temporary)
            os.symlink(self.slave_name, temporary)
            os.replace(temporary, link)
        self.port = FdPort(master, link or self.slave_name)

    @property
    def path(self) -> str:
        """Return what the bridge opens: the link, or the slave's name without one."""
        return self.link or self.slave_name

    def close(self) -> None:
        """Close master and slave (the link is left; it dangles until replaced)."""
        self.port.close()
        if self._slave >= 0:
            os.close(self._slave)
            self._slave = -1


class SerialPort:
    """
    A pyserial port (``serial.serial_for_url``) as the emulator's port, non-blocking.

    :param url: device path or pyserial URL.
    :param baud: baud rate.
    :raises serial.SerialException: if it cannot be opened.
    :raises ValueError: on a URL pyserial does not know.
    """

    def __init__(self, url: str, baud: int):
        self.name = url
        self._serial = serial.serial_for_url(url, baudrate=baud, timeout=0, write_timeout=0)

    def read(self) -> bytes:
        """Return the bytes available now."""
        waiting = self._serial.in_waiting
        return self._serial.read(min(max(waiting, 1), _READ_MAX))

    def write(self, data: bytes) -> int:
        """Write what the port takes now; return the count."""
        return self._serial.write(data) or 0

    def close(self) -> None:
        """Close the port."""
        self._serial.close()
