"""A small RFC 2217 (telnet serial) server in front of a pty, after pyserial's example server."""

from __future__ import annotations

import contextlib
import socket
import threading

import serial
from serial import rfc2217


class _PtySerial(serial.Serial):  # type: ignore[misc]
    """A pty has no modem-control lines: report them idle instead of failing the ioctl."""

    @property
    def cts(self) -> bool:
        return False

    @property
    def dsr(self) -> bool:
        return False

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return False

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass


class _Conn:
    """What `PortManager` writes its negotiation to."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock

    def write(self, data: bytes) -> None:
        self.sock.sendall(data)


class Rfc2217Server:
    """Serves `device` on 127.0.0.1:<port> to RFC 2217 clients (`rfc2217://127.0.0.1:<port>`)."""

    def __init__(self, device: str) -> None:
        self.device = device
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(0.05)
        self.port: int = self.listener.getsockname()[1]
        self._stop = threading.Event()
        self._conns: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._spawn(self._accept_loop)

    def _spawn(self, target: object) -> None:
        t = threading.Thread(target=target, daemon=True)  # type: ignore[arg-type]
        self._threads.append(t)
        t.start()

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self._conns.append(conn)
            self._spawn(lambda c=conn: self._serve(c))

    def _serve(self, conn: socket.socket) -> None:
        ser = _PtySerial(self.device, timeout=0.05)
        manager = rfc2217.PortManager(ser, _Conn(conn))
        conn.settimeout(0.05)
        done = threading.Event()

        def to_client() -> None:
            with contextlib.suppress(OSError, serial.SerialException):
                while not done.is_set():
                    data = ser.read(ser.in_waiting or 1)
                    if data:
                        conn.sendall(b"".join(manager.escape(data)))

        pump = threading.Thread(target=to_client, daemon=True)
        pump.start()
        try:
            while not self._stop.is_set():
                try:
                    data = conn.recv(1024)
                except TimeoutError:
                    continue
                if not data:
                    break
                ser.write(b"".join(manager.filter(data)))
        except OSError:
            pass  # the client went away
        finally:
            done.set()
            pump.join(1.0)
            ser.close()
            conn.close()

    def drop_clients(self) -> None:
        """Hang up on every client, as a serial-to-Ethernet bridge does when it reboots."""
        for c in self._conns:
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
        self._conns.clear()

    def close(self) -> None:
        """Stop serving and join every thread."""
        self._stop.set()
        self.drop_clients()
        self.listener.close()
        for t in self._threads:
            t.join(2.0)
