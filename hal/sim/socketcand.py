"""A CAN bus that crosses processes on a machine without SocketCAN: a small server that
speaks the socketcand protocol (rawmode) on a loopback TCP port and relays every frame
to every other client.  python-can's ``socketcand`` interface is the client, so the
simulator and the master connect to it exactly as they would to a real socketcand.

    hub = SocketcandHub(("127.0.0.1", 29536)).start()
    can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=29536)

Frames are relayed in the order each client sent them; there is no arbitration or bit
timing (bus load is computed, not observed).

The simulator of ``rpmctl sim --listen`` sits on the hub itself (``hub.local_bus()``): a
frame from a TCP client reaches the simulated drives in the hub's thread for that client,
and their answers go straight out to the TCP clients.  Two TCP hops per exchange instead
of four (the simulator as a socketcand client of its own server), and no second parser:
measured at 1 kHz, SYNC -> three TPDOs back at the master p50 ~650 us through the client,
which faulted ``stale_tpdo`` within a second.

The same wire can also be served on a Unix socket in binary frames (``serve_wire(path)``,
``rpmctl sim --wire PATH``) for python-can's interface ``rpmctl-sim``
(:mod:`rpmctl_hal.sim.wire`).  What one incoming chunk or packet makes the in-process nodes
send (a SYNC: every TPDO) leaves in one write per client, unless a frame another thread sends
meanwhile splits it (the order is kept either way).
"""

from __future__ import annotations

import errno
import logging
import os
import select
import socket
import stat
import threading
import time
from typing import Optional

import can

from . import wire

log = logging.getLogger(__name__)


class _Peer:
    """A client the hub relays frames to, holding them for one write (SocketcandHub.holding()):
    a frame not held goes out after every frame held before it, so the order is kept."""

    def __init__(self, hub: "SocketcandHub", sock: socket.socket):
        self.hub = hub
        self.sock = sock
        self.lock = threading.Lock()
        self.held: list = []
        self.alive = True

    def deliver(self, frame, hold: bool = False) -> None:
        with self.lock:
            if self._set_aside(frame):
                return
            self.held.append(frame)
            if not hold:
                self._write_held()

    def flush(self) -> None:
        with self.lock:
            if self.held:
                self._write_held()

    def _set_aside(self, frame) -> bool:  # (under the lock) True: kept back from the held frames
        return False

    def _write_held(self) -> None:  # (under the lock) the held frames out, and cleared
        raise NotImplementedError


class _Client(_Peer):
    binary = False  # takes socketcand's text frames

    def __init__(self, hub: "SocketcandHub", sock: socket.socket, addr):
        super().__init__(hub, sock)
        self.addr = addr
        self.raw = False
        self.opened = False
        self.pending: list[str] = []  # frames that arrived between "rawmode" and its grace period

    def send(self, text: str) -> None:
        with self.lock:
            self._sendall(text)

    def _sendall(self, text: str) -> None:  # (under the lock)
        try:
            self.sock.sendall(text.encode("ascii"))
        except OSError:
            self.alive = False

    def _set_aside(self, text: str) -> bool:
        if not self.raw:
            self.pending.append(text)
            return True
        return False

    def _write_held(self) -> None:
        text = "".join(self.held)
        self.held.clear()
        self._sendall(text)

    def serve(self) -> None:
        buf = ""
        try:
            self.send("< hi >")
            while self.alive and not self.hub._stop.is_set():
                try:
                    data = self.sock.recv(65536)
                except socket.timeout:
                    continue
                if not data:
                    break
                buf += data.decode("ascii", "replace")
                with self.hub.holding():
                    while True:
                        start = buf.find("<")
                        end = buf.find(">", start + 1)
                        if start < 0 or end < 0:
                            if start < 0:
                                buf = ""
                            break
                        self._command(buf[start + 1:end].strip())
                        buf = buf[end + 1:]
        except OSError:
            pass
        finally:
            self.alive = False
            self.hub._drop(self)
            try:
                self.sock.close()
            except OSError:
                pass

    def _go_raw(self) -> None:
        # the held-back frames go out before raw is set, under the lock deliver() takes while not raw:
        # a frame delivered meanwhile waits for them and follows them (order kept)
        with self.lock:
            pending, self.pending = self.pending, []
            if pending:
                self._sendall("".join(pending))
            self.raw = True

    def _command(self, cmd: str) -> None:
        parts = cmd.split()
        if not parts:
            return
        word = parts[0]
        if word == "open":
            self.send("< ok >")
        elif word == "rawmode":
            self.send("< ok >")
            self.opened = True
            # python-can's client reads the "< ok >" with one recv() and compares it whole:
            # frames are held back until it has surely read it, then sent in order
            threading.Timer(0.05, self._go_raw).start()
        elif word == "send" and len(parts) >= 3:
            try:
                can_id = int(parts[1], 16)
                n = int(parts[2], 16)
                data = bytes(int(b, 16) for b in parts[3:3 + n])
            except ValueError:
                self.send("< error bad send >")
                return
            self.hub._relay(self, can_id, len(parts[1]) > 3, data)
        elif word == "echo":
            if self.raw:
                self.deliver("< echo >")  # after the frames this chunk made before it
            else:
                self.send("< echo >")


class _WireClient(_Peer):
    """A client of the Unix-socket wire (python-can interface ``rpmctl-sim``): binary frames,
    one packet per write.  Writes never block: a client that does not read loses frames at
    its own queue, as a CAN receiver does (counted in ``dropped``), and holds no one."""

    binary = True
    opened = True

    def __init__(self, hub: "SocketcandHub", sock: socket.socket):
        super().__init__(hub, sock)
        self.dropped = 0

    def _write_held(self) -> None:
        held, per = self.held, wire.MAX_PACKET // wire.FRAME.size
        for k in range(0, len(held), per):
            try:
                self.sock.send(b"".join(held[k:k + per]), socket.MSG_DONTWAIT)
            except BlockingIOError:
                self.dropped += len(held[k:k + per])
            except OSError:
                self.alive = False
                break
        held.clear()

    def serve(self) -> None:
        hub = self.hub
        try:
            while self.alive and not hub._stop.is_set():
                if not select.select((self.sock,), (), (), 0.2)[0]:
                    continue
                packet = self.sock.recv(wire.RECV_SIZE)
                if not packet:
                    break
                with hub.holding():
                    for can_id, ext, rtr, _, data, n in wire.unpack(packet):  # (a client sends no error frame)
                        hub._relay(self, can_id, ext, data, rtr, n)
        except (OSError, ValueError, can.CanError) as err:
            log.info("rpmctl-sim client dropped: %s", err)
        finally:
            self.alive = False
            hub._drop(self)
            try:
                self.sock.close()
            except OSError:
                pass


class _Holding:
    """``with hub.holding():`` the frames this thread relays meanwhile are held, and leave
    in one write per client at the end (of the outermost holding)."""

    def __init__(self, hub: "SocketcandHub"):
        self.hub = hub
        self.outer = False

    def __enter__(self):
        here = self.hub._held_here
        self.outer = not getattr(here, "on", False)
        here.on = True

    def __exit__(self, *exc):
        if self.outer:
            self.hub._held_here.on = False
            for c in self.hub._clients:
                if c.held:
                    c.flush()


class _ToClients(can.Listener):
    """The in-process nodes' frames, out to the TCP clients."""

    def __init__(self, hub: "SocketcandHub"):
        self.hub = hub

    def on_message_received(self, msg: can.Message) -> None:
        self.hub._relay(None, msg.arbitration_id, msg.is_extended_id, bytes(msg.data), msg.is_remote_frame, msg.dlc,
                        msg.is_error_frame)


class SocketcandHub:
    """The wire: relays each client's frames to all the others."""

    def __init__(self, address=("127.0.0.1", 29536)):
        host, port = address
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError(f"the simulator's socketcand server listens on loopback only, not {host!r}")
        self.address = (host, int(port))
        self._srv: Optional[socket.socket] = None
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.frames = 0
        self._local = None  # LoopbackHub of the in-process nodes (local_bus())
        self._bridge = None  # its bus on which the TCP clients' frames enter
        self._held_here = threading.local()  # .on: this thread holds the frames it relays (holding())
        self._wire: Optional[socket.socket] = None
        self.wire_path: Optional[str] = None
        self._wire_inode = None

    def local_bus(self, channel: str = "sim"):
        """A python-can bus for an in-process node on this wire (the simulator): it receives
        every TCP client's frames synchronously, in the hub's thread for that client, and what
        it sends goes to every client.  Error and remote frames reach the clients of the Unix
        socket (rpmctl-sim), not the TCP ones (socketcand's rawmode frames are data frames)."""
        from .loopback import LoopbackHub

        with self._lock:
            if self._local is None:
                self._local = LoopbackHub()
                self._bridge = self._local.bus(channel="socketcand-bridge")
                self._bridge.attach([_ToClients(self)])
        return self._local.bus(channel=channel)

    def start(self) -> "SocketcandHub":
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(self.address)
        srv.listen(16)
        srv.settimeout(0.2)
        self.address = srv.getsockname()
        self._srv = srv
        threading.Thread(target=self._accept, args=(srv, self._tcp_client), name="socketcand-accept",
                         daemon=True).start()
        return self

    def serve_wire(self, path: str) -> "SocketcandHub":
        """The same wire on a Unix socket (``SOCK_SEQPACKET``) for python-can's interface
        ``rpmctl-sim``: binary frames, one packet per write.  A stale socket file (nobody
        accepting on it) is replaced; one with a live server behind it is an error."""
        path = os.path.abspath(str(path))
        try:
            st = os.stat(path)
        except FileNotFoundError:
            st = None
        if st is not None:
            if not stat.S_ISSOCK(st.st_mode):
                raise OSError(errno.EEXIST, f"{path} exists and is not a socket (left alone)")
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            probe.settimeout(1.0)
            try:
                probe.connect(path)
            except ConnectionRefusedError:
                os.unlink(path)  # a socket nobody accepts on: left by a server that died
            except OSError as err:
                raise OSError(err.errno, f"{path}: a socket that cannot be probed ({err.strerror or err}); left alone") from None
            else:
                raise OSError(errno.EADDRINUSE, f"{path}: another simulator serves it")
            finally:
                probe.close()
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            srv.bind(path)
            srv.listen(16)
        except OSError:
            srv.close()
            raise
        srv.settimeout(0.2)
        st = os.stat(path)
        self._wire, self.wire_path, self._wire_inode = srv, path, (st.st_dev, st.st_ino)
        threading.Thread(target=self._accept, args=(srv, self._wire_client), name="rpmctl-sim-accept",
                         daemon=True).start()
        return self

    def _wire_client(self, sock: socket.socket, addr) -> _WireClient:
        sock.setblocking(True)
        return _WireClient(self, sock)

    def _tcp_client(self, sock: socket.socket, addr) -> _Client:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(0.5)
        return _Client(self, sock, addr)

    def holding(self) -> _Holding:
        return _Holding(self)

    @property
    def port(self) -> int:
        return self.address[1]

    def _accept(self, srv: socket.socket, client) -> None:
        """Accepts on ``srv`` until stop(); ``client(sock, addr)`` makes each client, served on a thread."""
        while not self._stop.is_set():
            try:
                sock, addr = srv.accept()
            except socket.timeout:
                continue
            except OSError:
                break
            c = client(sock, addr)
            with self._lock:
                self._clients = self._clients + [c]
            threading.Thread(target=c.serve, name=f"{srv.family.name.lower()}-client", daemon=True).start()

    def _drop(self, c: _Client) -> None:
        with self._lock:
            self._clients = [x for x in self._clients if x is not c]

    def _relay(self, sender, can_id: int, extended: bool, data: bytes, remote: bool = False, dlc: int = 0,
               error: bool = False) -> None:
        """A frame from ``sender`` (None: an in-process node) to every other client and, from
        a client, to the in-process nodes.  Held (see holding()) in a thread that holds."""
        self.frames += 1
        hold = getattr(self._held_here, "on", False)
        text = frame = None
        for c in self._clients:
            if c is sender or not c.opened or not c.alive:
                continue
            if c.binary:
                if frame is None:
                    frame = wire.pack_frame(can_id, extended, remote, data, dlc, error)
                c.deliver(frame, hold)
            elif not (remote or error):  # socketcand's rawmode frames are data frames
                if text is None:
                    ident = f"{can_id:08X}" if extended else f"{can_id:03X}"
                    text = f"< frame {ident} {time.time():.6f} {data.hex().upper()} >"
                c.deliver(text, hold)
        bridge = self._bridge
        if bridge is not None and sender is not None:
            bridge.send(can.Message(arbitration_id=can_id, is_extended_id=extended, data=data,
                                    is_remote_frame=remote, dlc=dlc if remote else len(data)))

    def stop(self) -> None:
        self._stop.set()
        for srv in (self._srv, self._wire):
            if srv is not None:
                try:
                    srv.close()
                except OSError:
                    pass
        if self.wire_path is not None:
            try:  # only the socket file this hub made (another may have replaced it)
                st = os.stat(self.wire_path)
                if (st.st_dev, st.st_ino) == self._wire_inode:
                    os.unlink(self.wire_path)
            except OSError:
                pass
        for c in list(self._clients):
            c.alive = False
            try:
                c.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
