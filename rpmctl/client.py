"""The control socket's protocol, and the client side of it.

One JSON object per line each way.  Every request has a schema (:data:`REQUESTS`, pydantic
like the profiles): an unknown ``cmd``, an unknown key or a value of the wrong type is
refused with the key named (``{"ok": false, "error": "...", "field": "speed"}``), and
nothing is done.  Replies always carry ``ok``; job messages carry ``event``
(``started``, ``progress``, ``done``, ``rejected``).

Jobs carry everything they need: the trajectory's *content* (the service's unit hides the
users' home and temporary directories), the client's profile when one was chosen (the
daemon refuses a job whose profile differs from its own: it cannot honour it), and every
other option; an option the daemon cannot honour is refused (``event: rejected``, exit 2),
never dropped.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from typing import Iterator, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .errors import RpmctlError

DEFAULT_SOCKET = "/run/rpmctl/control.sock"
PROTOCOL_VERSION = 2
MAX_TEXT = 4 * 1024 * 1024  # a trajectory or profile sent inline


# ------------------------------------------------------------------ the requests
class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class StatusRequest(_Request):
    cmd: Literal["status"]


class EnableRequest(_Request):
    cmd: Literal["enable"]


class DisableRequest(_Request):
    cmd: Literal["disable"]


class StopRequest(_Request):
    cmd: Literal["stop"]


class EstopRequest(_Request):
    cmd: Literal["estop"]


class ResetRequest(_Request):
    cmd: Literal["reset"]


class TrackRequest(_Request):
    cmd: Literal["track"]
    name: str = Field(min_length=1, max_length=200)  # for messages and the log's name
    trajectory: str = Field(min_length=1, max_length=MAX_TEXT)  # the trajectory YAML's content
    output: Optional[str] = Field(None, max_length=4096)  # absolute, resolved by the client
    profile: Optional[dict] = None  # the client's profile (profile_to_dict) when it chose one
    profile_source: Optional[str] = Field(None, max_length=4096)
    sim_build: Optional[str] = Field(None, max_length=4096)
    faults: list[str] = []
    plot: Optional[str] = Field(None, max_length=4096)
    realtime: bool = False


class CalibrateRequest(_Request):
    cmd: Literal["calibrate"]
    path: str = Field(min_length=1, max_length=MAX_TEXT)  # a built-in name, or a trajectory YAML's content
    validation: str = Field("validation_circle", min_length=1, max_length=MAX_TEXT)
    datum: str = Field("mean_length", max_length=200)
    seed: int = 1
    maxiter: Optional[int] = Field(None, ge=1, le=100_000)
    paper_settings: bool = False
    output: Optional[str] = Field(None, max_length=4096)
    log: Optional[str] = Field(None, max_length=4096)
    profile: Optional[dict] = None
    profile_source: Optional[str] = Field(None, max_length=4096)
    sim_build: Optional[str] = Field(None, max_length=4096)
    faults: list[str] = []
    plot: Optional[str] = Field(None, max_length=4096)
    line_check: bool = False


REQUESTS: dict[str, type[_Request]] = {
    "status": StatusRequest, "enable": EnableRequest, "disable": DisableRequest, "stop": StopRequest,
    "estop": EstopRequest, "reset": ResetRequest, "track": TrackRequest, "calibrate": CalibrateRequest,
}


class ProtocolError(RpmctlError):
    """A request that does not follow the protocol; ``field`` names the key."""

    def __init__(self, message: str, field: Optional[str] = None):
        super().__init__(message)
        self.field = field

    def reply(self) -> dict:
        return {"ok": False, "error": str(self), "field": self.field}


def parse_request(line: bytes) -> _Request:
    """One request line -> its validated model, or ProtocolError naming what is wrong."""
    try:
        obj = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ProtocolError(f"malformed request: not JSON ({err})") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("cmd"), str):
        raise ProtocolError("malformed request: expected an object with a string 'cmd'", "cmd")
    cmd = obj["cmd"]
    model = REQUESTS.get(cmd)
    if model is None:
        raise ProtocolError(f"unknown cmd {cmd[:40]!r}; allowed: {', '.join(REQUESTS)}", "cmd")
    try:
        return model.model_validate(obj)
    except ValidationError as err:
        raise _translate(cmd, model, err) from None


def _translate(cmd: str, model, err: ValidationError) -> ProtocolError:
    errs = err.errors(include_url=False)
    order = {"extra_forbidden": 0, "missing": 2}  # an unknown key first: it explains a missing one
    e = min(errs, key=lambda x: order.get(x["type"], 1))
    key = ".".join(str(p) for p in e["loc"]) or "cmd"
    top = str(e["loc"][0]) if e["loc"] else "cmd"
    allowed = ", ".join(model.model_fields)
    if e["type"] == "extra_forbidden":
        return ProtocolError(f"{cmd}: unknown key {top!r}; {cmd} takes: {allowed}", top)
    if e["type"] == "missing":
        return ProtocolError(f"{cmd}: key {top!r} is required", top)
    got = repr(e.get("input"))
    got = got if len(got) <= 60 else got[:57] + "..."
    return ProtocolError(f"{cmd}: key {key!r}: {e['msg'].lower()} (got {got})", top)


# ------------------------------------------------------------------ the client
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
        try:
            self.sock.sendall((json.dumps(req) + "\n").encode())
        except OSError as err:
            raise RpmctlError(f"the daemon at {self.path} closed the connection ({err.strerror or err})") from None

    def replies(self) -> Iterator[dict]:
        while True:
            while b"\n" not in self._buf:
                try:
                    data = self.sock.recv(65536)
                except socket.timeout:
                    raise RpmctlError(f"the daemon at {self.path} did not answer in time") from None
                except OSError as err:
                    raise RpmctlError(f"the daemon at {self.path}: {err.strerror or err}") from None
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

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def ask(path: str, req: dict, timeout: float = 10.0) -> dict:
    with DaemonClient(path, timeout) as c:
        return c.request(req)


def daemon_running(path: str) -> bool:
    if not os.path.exists(path):
        return False
    try:
        DaemonClient(path, timeout=1.0).close()
        return True
    except RpmctlError:
        return False


def wait_ready(path: str, timeout_s: float, *, poll_s: float = 0.1) -> dict:
    """Poll ``status`` until the daemon says ``ready`` (bus up, a fresh estimate); the last
    status.  RpmctlError naming the daemon's reason when it is not ready in time."""
    t_end = time.monotonic() + timeout_s
    last: dict = {}
    while True:
        try:
            last = ask(path, {"cmd": "status"}, timeout=max(1.0, min(10.0, timeout_s)))
        except RpmctlError as err:
            last = {"ready": False, "not_ready": str(err)}
        if last.get("ready") or last.get("state") == "fault":  # a fault: the command's reply says why
            return last
        if time.monotonic() >= t_end:
            raise RpmctlError(f"the daemon at {path} is not ready after {timeout_s:g} s: "
                              f"{last.get('not_ready') or last.get('error') or 'no reason given'}")
        time.sleep(poll_s)


def run_job(path: str, request: dict, *, json_out: bool, ready_timeout_s: float = 30.0,
            show_progress: bool = True) -> tuple[str, dict]:
    """Hand a job to the daemon, streaming its progress to stderr; (final event, final reply).

    The final event is ``done`` or ``rejected`` (or ``error`` for a refusal without one)."""
    wait_ready(path, ready_timeout_s)
    interrupted = False
    with DaemonClient(path, timeout=3600) as c:
        c.send(request)
        final = None
        replies = c.replies()
        while True:
            try:
                r = next(replies, None)
            except KeyboardInterrupt:
                if interrupted:  # a second Ctrl-C: leave; the job goes on on the daemon
                    raise
                interrupted = True  # the first: a ramped stop of this job, then its result
                print(f"\n{request['cmd']}: interrupted: asking the daemon to stop the job", file=sys.stderr)
                ask(path, {"cmd": "stop"})
                replies = c.replies()  # the interrupted generator is closed; the buffer is kept
                continue
            if r is None:
                break
            ev = r.get("event")
            if ev == "progress":
                if show_progress and not json_out and "t" in r:
                    of = r.get("of")
                    of_s = f" / {of:.1f}" if isinstance(of, (int, float)) else ""
                    print(f"\r{request['cmd']}: {r['t']:.1f}{of_s} s ({r.get('mode', '')})", end="", file=sys.stderr)
                continue
            if ev == "started":
                print(f"{request['cmd']}: job {r['job']} started on the daemon, log {r.get('log')}", file=sys.stderr)
                continue
            final = r
            break
        if show_progress and not json_out:
            print(file=sys.stderr)
    if final is None:
        raise RpmctlError("the daemon closed the connection before the job finished")
    if interrupted:
        final["interrupted"] = True
    return final.get("event") or ("error" if not final.get("ok") else "done"), final
