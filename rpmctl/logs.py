"""Reading rpmctl's MCAP logs back: replay, offline identification, tests.

The file is read sequentially with the ``mcap`` stream reader (CRCs checked), so a
truncated file (a run killed hard) is read up to where it breaks and says so.  A file
from elsewhere gets a clear error: not MCAP, not rpmctl's, a newer schema, a topic
missing.
"""

from __future__ import annotations

import json
import logging
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator, Optional

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from .errors import LogError
from .recorder import PROFILE, SCHEMA_VERSION

log = logging.getLogger(__name__)


class LogFile:
    def __init__(self, path: Path, need: Iterable[str] = ()):
        self.path = Path(path)
        self.header: Optional[Header] = None
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.channels: dict[int, str] = {}
        self.by_topic: dict[str, list[tuple[int, bytes]]] = {}
        self.truncated: Optional[str] = None
        self._read()
        self._check(tuple(need))

    def _read(self) -> None:
        try:
            f = open(self.path, "rb")
        except OSError as err:
            raise LogError(f"{self.path}: cannot open: {err.strerror}") from err
        with f:
            reader = StreamReader(f, validate_crcs=True, record_size_limit=1 << 28)
            try:
                for rec in reader.records:
                    if isinstance(rec, Message):
                        topic = self.channels.get(rec.channel_id)
                        if topic is not None:
                            self.by_topic.setdefault(topic, []).append((rec.log_time, rec.data))
                    elif isinstance(rec, Channel):
                        self.channels[rec.id] = rec.topic
                    elif isinstance(rec, Header):
                        self.header = rec
                    elif isinstance(rec, Metadata):
                        self.metadata[rec.name] = dict(rec.metadata)
                    elif isinstance(rec, Attachment):
                        self.attachments[rec.name] = bytes(rec.data)
            except (McapError, EOFError, ValueError, OSError, KeyError, IndexError) as err:
                if self.header is None:
                    raise LogError(f"{self.path}: not an MCAP file ({type(err).__name__}: {err})") from None
                n = sum(len(v) for v in self.by_topic.values())
                self.truncated = (f"{self.path}: the file is damaged or truncated ({type(err).__name__}: {err}); "
                                  f"read {n} messages up to where it breaks")
                log.warning("%s", self.truncated)
            except Exception as err:  # zstd and struct errors from a damaged chunk
                if self.header is None:
                    raise LogError(f"{self.path}: not an MCAP file ({type(err).__name__}: {err})") from None
                n = sum(len(v) for v in self.by_topic.values())
                self.truncated = (f"{self.path}: the file is damaged ({type(err).__name__}: {err}); "
                                  f"read {n} messages up to where it breaks")
                log.warning("%s", self.truncated)
        if self.header is None:
            raise LogError(f"{self.path}: not an MCAP file (no header)")

    def _check(self, need) -> None:
        if self.header.profile != PROFILE:
            raise LogError(f"{self.path}: not an rpmctl log (MCAP profile {self.header.profile!r}, "
                           f"library {self.header.library!r})")
        md = self.metadata.get("rpmctl")
        if md is None:
            raise LogError(f"{self.path}: no rpmctl metadata record: cannot tell its schema version")
        try:
            version = int(md.get("schema_version", "?"))
        except ValueError:
            raise LogError(f"{self.path}: schema_version {md.get('schema_version')!r} is not a number") from None
        if version > SCHEMA_VERSION:
            raise LogError(f"{self.path}: schema version {version} is newer than this rpmctl reads "
                           f"({SCHEMA_VERSION}); upgrade rpmctl")
        if version < 1:
            raise LogError(f"{self.path}: unknown schema version {version}")
        missing = [t for t in need if t not in self.by_topic]
        if missing:
            have = ", ".join(sorted(self.by_topic)) or "none"
            raise LogError(f"{self.path}: topic(s) {', '.join(missing)} missing (the log has: {have})")

    @property
    def start_ns(self) -> int:
        return int(self.metadata.get("rpmctl", {}).get("start_ns", 0))

    def messages(self, topic: str) -> Iterator[dict]:
        for _, data in self.by_topic.get(topic, ()):
            yield json.loads(data)

    def count(self, topic: str) -> int:
        return len(self.by_topic.get(topic, ()))


@contextmanager
def open_log(path, need: Iterable[str] = ()):
    yield LogFile(Path(path), need)
