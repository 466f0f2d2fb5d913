"""``sotif-loopback``: a python-can bus between processes of one machine, over Unix datagram sockets.

For machines without SocketCAN's ``vcan`` module (containers, CI runners). None of python-can's
own interfaces fits there: ``virtual`` stays inside one process; ``udp_multicast`` sends through
the default route's interface (so frames reach the local network even with TTL 1), needs a
multicast route and the msgpack package; ``socketcand`` needs a socketcand daemon on a SocketCAN
host. A Unix socket cannot leave the machine.

A channel is a directory (a bare name such as ``sil0`` is a directory under the temporary folder).
Every bus on the channel binds one datagram socket there, and a frame sent goes to every other
socket in it: CAN's broadcast, with no broker process. A peer whose socket refuses (its process
died) is removed; a peer whose receive queue is full misses the frame, as a CAN controller's
receive overrun would. Frames are timestamped on reception. Registered with python-can as the
``can.interface`` entry point ``sotif-loopback``, so ``can.Bus(interface="sotif-loopback",
channel=...)`` works once the package is installed.
"""

from __future__ import annotations

import os
import select
import socket
import struct
import tempfile
import time
import uuid
from pathlib import Path

import can

INTERFACE = "sotif-loopback"
_HEADER = struct.Struct("<IBB")     # arbitration id, flags, dlc; then the data bytes
_EXTENDED, _REMOTE, _ERROR, _FD, _BRS, _ESI = (1 << i for i in range(6))
_MAX_DATAGRAM = _HEADER.size + 64
_MAX_SOCKET_PATH = 107              # sun_path holds 108 bytes with the terminating NUL


def is_named_channel(channel: str) -> bool:
    """A bare name (a folder under the temporary folder, created on use), not a path."""
    return os.sep not in channel and not channel.startswith(".")


def channel_dir(channel: str) -> Path:
    """The directory a channel names: a path as given, a bare name under the temporary folder."""
    if is_named_channel(channel):
        return Path(tempfile.gettempdir()) / f"sotif-can-{os.getuid()}" / channel
    return Path(channel)


class LoopbackBus(can.BusABC):
    """A python-can bus whose peers are the other buses bound to the same channel directory."""

    def __init__(self, channel: str, can_filters=None, receive_own_messages: bool = False, **kwargs):
        if not isinstance(channel, str) or not channel:
            raise can.CanInitializationError("the sotif-loopback channel is a directory or a name, got "
                                             f"{channel!r}")
        self.dir = channel_dir(channel)
        try:
            # A named channel's folder is ours to create; a path's parent must exist (a typo fails).
            self.dir.mkdir(mode=0o700, parents=is_named_channel(channel), exist_ok=True)
        except OSError as exc:
            raise can.CanInitializationError(f"cannot use {self.dir} as a sotif-loopback channel "
                                             f"({exc.strerror})") from None
        if not self.dir.is_dir():
            raise can.CanInitializationError(f"{self.dir} is not a directory")
        self._path = self.dir / f"{os.getpid()}-{uuid.uuid4().hex[:8]}.sock"
        if len(os.fsencode(self._path)) > _MAX_SOCKET_PATH:
            raise can.CanInitializationError(f"channel path too long for a Unix socket: {self.dir}")
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            self._sock.bind(os.fspath(self._path))
        except OSError as exc:
            self._sock.close()
            raise can.CanInitializationError(f"cannot bind in {self.dir} ({exc.strerror})") from None
        self._sock.setblocking(False)
        self.receive_own_messages = receive_own_messages
        self.channel = str(channel)
        self.channel_info = f"{INTERFACE} {self.dir}"
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def fileno(self) -> int:
        return self._sock.fileno()

    # ----------------------------------------------------------------------------------- send
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        flags = ((_EXTENDED if msg.is_extended_id else 0) | (_REMOTE if msg.is_remote_frame else 0)
                 | (_ERROR if msg.is_error_frame else 0) | (_FD if msg.is_fd else 0)
                 | (_BRS if msg.bitrate_switch else 0) | (_ESI if msg.error_state_indicator else 0))
        datagram = _HEADER.pack(msg.arbitration_id, flags, msg.dlc) + bytes(msg.data)
        own = self._path.name
        try:
            peers = [e.path for e in os.scandir(self.dir) if e.name.endswith(".sock")
                     and (e.name != own or self.receive_own_messages)]
        except OSError as exc:
            raise can.CanOperationError(f"channel {self.dir} unreadable ({exc.strerror})") from None
        for peer in peers:
            try:
                self._sock.sendto(datagram, socket.MSG_DONTWAIT, peer)
            except ConnectionRefusedError:      # nobody bound: the peer's process died
                _unlink(peer)
            except (FileNotFoundError, BlockingIOError):   # gone meanwhile / its queue is full
                pass
            except OSError as exc:
                raise can.CanOperationError(f"send to {peer} failed ({exc.strerror})") from None

    # -------------------------------------------------------------------------------- receive
    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            ready, _, _ = select.select([self._sock], [], [], timeout)
        except ValueError:      # the socket was closed by shutdown()
            return None, False
        if not ready:
            return None, False
        try:
            datagram = self._sock.recv(_MAX_DATAGRAM)
        except BlockingIOError:
            return None, False
        arbitration_id, flags, dlc = _HEADER.unpack_from(datagram)
        msg = can.Message(timestamp=time.time(), arbitration_id=arbitration_id, is_extended_id=bool(flags & _EXTENDED),
                          is_remote_frame=bool(flags & _REMOTE), is_error_frame=bool(flags & _ERROR),
                          is_fd=bool(flags & _FD), bitrate_switch=bool(flags & _BRS),
                          error_state_indicator=bool(flags & _ESI), dlc=dlc, data=datagram[_HEADER.size:],
                          channel=self.channel, is_rx=True)
        return msg, False

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        self._sock.close()
        _unlink(self._path)


def _unlink(path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass
