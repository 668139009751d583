"""Talking to a running daemon over its control socket: one JSON object per line each way."""

from __future__ import annotations

import json
import os
import socket
import sys
from typing import Iterator, Optional

from .errors import RpmctlError

DEFAULT_SOCKET = "/run/rpmctl/control.sock"


def socket_path(args) -> str:
    return getattr(args, "socket", None) or os.environ.get("RPMCTL_SOCKET") or DEFAULT_SOCKET


class DaemonClient:
    def __init__(self, path: str, timeout: float = 10.0):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        try:
            self.sock.connect(path)
        except OSError as err:
            self.sock.close()
            raise RpmctlError(f"no rpmctl daemon at {path}: {err.strerror or err}") from None
        self._buf = b""

    def send(self, req: dict) -> None:
        self.sock.sendall((json.dumps(req) + "\n").encode())

    def replies(self) -> Iterator[dict]:
        while True:
            while b"\n" not in self._buf:
                try:
                    data = self.sock.recv(65536)
                except socket.timeout:
                    raise RpmctlError(f"the daemon at {self.path} did not answer in time") from None
                if not data:
                    return
                self._buf += data
            line, self._buf = self._buf.split(b"\n", 1)
            yield json.loads(line)

    def request(self, req: dict) -> dict:
        self.send(req)
        for r in self.replies():
            return r
        raise RpmctlError(f"the daemon at {self.path} closed the connection")

    def close(self) -> None:
        self.sock.close()


def daemon_running(path: str) -> bool:
    if not os.path.exists(path):
        return False
    try:
        DaemonClient(path, timeout=1.0).close()
        return True
    except RpmctlError:
        return False


def try_daemon(args, request: dict) -> Optional[int]:
    """Hand a job to the daemon if one listens (streaming its progress to stderr); None
    when there is none (the caller runs standalone)."""
    path = socket_path(args)
    if not daemon_running(path):
        return None
    c = DaemonClient(path, timeout=3600)
    try:
        c.send(request)
        final = None
        for r in c.replies():
            ev = r.get("event")
            if ev == "progress" and not getattr(args, "json", False):
                if "t" in r:
                    print(f"\r{request['cmd']}: {r['t']:.1f} / {r['of']:.1f} s ({r['mode']})", end="", file=sys.stderr)
                continue
            if ev == "started":
                print(f"{request['cmd']}: job {r['job']} started on the daemon, log {r['log']}", file=sys.stderr)
                continue
            final = r
            if ev in ("done", "rejected") or not r.get("ok", True) or ev is None:
                break
        print(file=sys.stderr)
    finally:
        c.close()
    if final is None:
        raise RpmctlError("the daemon closed the connection before the job finished")
    if getattr(args, "json", False):
        print(json.dumps(final, indent=2))
    else:
        for k, v in final.items():
            print(f"{k:16s}{v}")
    if final.get("event") == "rejected":
        return 2
    return 0 if final.get("ok") else 1
