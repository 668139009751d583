"""Live view in Foxglove: the recorder's topics over the Foxglove WebSocket protocol.

Built on Foxglove's own SDK (``foxglove-sdk`` on PyPI: the protocol, the server and its
per-client queues are theirs, none of it written here).  Off by default; bound to
127.0.0.1 unless configured.  The server (:class:`LiveServer`) runs in the recorder's
writer process (:mod:`rpmctl.recorder`), whose writer calls :meth:`LiveServer.publish`
with the JSON it has already encoded for the log, so neither the loop nor its process
waits on a client: a slow client fills the SDK's per-client backlog
(``message_backlog_size``) and loses messages there.  :class:`Live` is the loop's
process's handle on it: it starts the server there and raises :class:`LiveError` at
once if it cannot bind; pass it to :class:`rpmctl.recorder.Recorder` as ``live=``.

Topics: everything the log has (``/joint_state``, ``/task_state``, ``/reference``,
``/command``, ``/loop``, ``/events``, ``/scene``, ``/tf``, ...), each with the same schema
as in the MCAP file.
"""

from __future__ import annotations

import logging
import threading
from typing import Optional

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


class LiveError(RuntimeError):
    pass


class Live:
    """A Foxglove WebSocket server in this process's recorder writer process."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, name: str = "rpmctl",
                 backlog: int = 1024):
        self.host = host
        self.port = port
        self._name = name
        self._backlog = backlog
        self._closed = False
        self._start()
        log.info("live view: ws://%s:%d (Foxglove: open connection, Foxglove WebSocket)", host, self.port)

    def _start(self) -> None:
        from .recorder import writer_service

        service = writer_service()
        lid = service.new_id()
        try:
            status, _, bound, err = service.request(("live", lid, self.host, self.port, self._name, self._backlog))
        except RuntimeError as e:
            raise LiveError(f"cannot serve Foxglove WebSocket on {self.host}:{self.port}: {e}") from e
        if status != "ok":
            raise LiveError(err)
        self.service, self.lid, self.port = service, lid, int(bound)

    def restart(self) -> bool:
        """The server again, in this process's current writer process, if the one it ran in
        died or was killed as stuck (a recorder does this when it opens: the daemon keeps one
        Live for all its jobs).  Same host and port; False (and a warning) if it cannot."""
        if self._closed or self.service.alive():
            return not self._closed
        try:
            self._start()
        except LiveError as err:
            log.warning("live view: its writer process ended and the server cannot start again: %s", err)
            return False
        log.warning("live view: its writer process ended; serving again on %s", self.url)
        return True

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def close(self) -> None:
        """Stop the server.  Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.service.alive():
                self.service.request(("live_close", self.lid), timeout_s=2.0)  # (a stuck writer: no long wait at a shutdown)
        except RuntimeError as err:  # leaving anyway
            log.debug("live view stop: %s", err)


class LiveServer:
    """One Foxglove WebSocket server and its channels (in the process that publishes)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, name: str = "rpmctl",
                 backlog: int = 1024):
        try:
            import foxglove
        except ImportError as err:  # a dependency, so this means a broken install
            raise LiveError(f"live view needs the foxglove-sdk package: {err}") from err
        self._fx = foxglove
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx,
                                                message_backlog_size=backlog)
        except Exception as err:  # the SDK raises its own error types for a port in use etc.
            raise LiveError(f"cannot serve Foxglove WebSocket on {host}:{port}: {err}") from err
        self.host = host
        self.port = int(self.server.port)
        self._channels: dict[str, object] = {}
        self._lock = threading.Lock()
        self.published = 0

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def channel(self, topic: str, schema_name: str, schema_data: bytes):
        with self._lock:
            ch = self._channels.get(topic)
            if ch is None:
                sch = self._fx.Schema(name=schema_name, encoding="jsonschema", data=schema_data)
                ch = self._fx.Channel(topic, schema=sch, message_encoding="json", context=self._ctx)
                self._channels[topic] = ch
            return ch

    def publish(self, topic: str, log_time_ns: int, payload: bytes,
                schema_name: Optional[str] = None, schema_data: Optional[bytes] = None) -> None:
        """Send one JSON message (already encoded) to the subscribed clients; cheap when none."""
        ch = self._channels.get(topic)
        if ch is None:
            if schema_name is None:
                return
            ch = self.channel(topic, schema_name, schema_data or b"{}")
        if ch.has_sinks():
            ch.base.log(payload, log_time_ns)
            self.published += 1

    def close(self) -> None:
        try:
            self.server.stop()
        except Exception as err:  # leaving anyway
            log.debug("live view stop: %s", err)
