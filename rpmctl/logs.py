"""Reading rpmctl's MCAP logs back: replay, offline identification, tests.

The file is walked record by record from the start, so a truncated file (a run killed
hard) is read up to where it breaks and says so.  The rare records (header, chunk,
metadata, attachment) are decoded with ``mcap``'s own record classes; messages and
channels are split with :mod:`struct` and the per-message index records are skipped,
because the library's per-record Python parsing was the bottleneck of replay (measured:
about 5 us a message with mcap's StreamReader against about 1 us here), and message
payloads are decoded with orjson (measured 0.8 us against 4.5 us for json).  A file
from elsewhere gets a clear error: not MCAP, not rpmctl's, a newer schema, a topic
missing.
"""

from __future__ import annotations

import io
import logging
import struct
import zlib
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator, Optional

import orjson
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Chunk, Header, Metadata

from .errors import LogError
from .recorder import PROFILE, SCHEMA_VERSION

log = logging.getLogger(__name__)
MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))


class LogFile:
    def __init__(self, path: Path, need: Iterable[str] = (), topics: Optional[Iterable[str]] = None):
        """``topics``: keep only these topics' messages (None: all); ``need``: fail without them."""
        self.path = Path(path)
        self._keep = None if topics is None else set(topics) | {"/events"}
        self.header: Optional[Header] = None
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.channels: dict[int, str] = {}  # the kept ones
        self.all_topics: set[str] = set()
        self.by_topic: dict[str, list[tuple[int, bytes]]] = {}
        self.truncated: Optional[str] = None
        self._read()
        self._check(tuple(need))

    def _read(self) -> None:
        try:
            buf = self.path.read_bytes()
        except OSError as err:
            raise LogError(f"{self.path}: cannot open: {err.strerror}") from err
        if buf[:8] != MAGIC:
            raise LogError(f"{self.path}: not an MCAP file (bad magic {buf[:8]!r})")
        off, end = 8, len(buf)
        head = struct.Struct("<BQ").unpack_from
        footer = False
        try:
            while off < end:
                if end - off < 9:
                    raise McapError(f"{end - off} stray bytes at offset {off}")
                op, length = head(buf, off)
                body, nxt = off + 9, off + 9 + length
                if nxt > end:
                    raise McapError(f"record 0x{op:02X} at offset {off} runs past the end of the file")
                if op == Opcode.CHUNK:
                    self._chunk(Chunk.read(ReadDataStream(io.BytesIO(buf[body:nxt]))))
                elif op == Opcode.MESSAGE:
                    self._message(buf, body, length)
                elif op == Opcode.CHANNEL:
                    self._channel(buf, body)
                elif op == Opcode.HEADER:
                    self.header = Header.read(ReadDataStream(io.BytesIO(buf[body:nxt])))
                elif op == Opcode.METADATA:
                    rec = Metadata.read(ReadDataStream(io.BytesIO(buf[body:nxt])))
                    self.metadata[rec.name] = dict(rec.metadata)
                elif op == Opcode.ATTACHMENT:
                    rec = Attachment.read(ReadDataStream(io.BytesIO(buf[body:nxt])))
                    self.attachments[rec.name] = bytes(rec.data)
                elif op == Opcode.FOOTER:
                    footer = True
                    break  # the summary section repeats what was read; MESSAGE_INDEX etc. are skipped
                off = nxt
            if not footer:
                n = sum(len(v) for v in self.by_topic.values())
                self.truncated = (f"{self.path}: ends without a footer at byte {end}: the recording was not "
                                  f"finished (killed?); read {n} messages")
                log.warning("%s", self.truncated)
        except Exception as err:  # McapError, struct.error, zstd errors: a damaged or truncated file
            if self.header is None:
                raise LogError(f"{self.path}: not an MCAP file ({type(err).__name__}: {err})") from None
            n = sum(len(v) for v in self.by_topic.values())
            self.truncated = (f"{self.path}: the file is damaged or truncated at byte {off} of {end} "
                              f"({type(err).__name__}: {err}); read {n} messages up to where it breaks")
            log.warning("%s", self.truncated)
        if self.header is None:
            if len(buf) == len(MAGIC):  # what the recorder writes first: its writer never began the file
                raise LogError(f"{self.path}: an empty recording (the MCAP magic only: the recorder's writer "
                               f"process was killed or stuck before it wrote the header)")
            raise LogError(f"{self.path}: not an MCAP file (no header)")

    _MSG = struct.Struct("<HIQQ")
    _CH = struct.Struct("<HHI")

    def _chunk(self, chunk: Chunk) -> None:
        if chunk.compression == "zstd":
            buf = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "":
            buf = chunk.data
        else:
            raise McapError(f"chunk compression {chunk.compression!r} is not supported")
        if chunk.uncompressed_crc and zlib.crc32(buf) != chunk.uncompressed_crc:
            raise McapError("chunk CRC mismatch")
        off, end = 0, len(buf)
        unpack_len = struct.Struct("<BQ").unpack_from
        msg = self._MSG.unpack_from
        channels, by_topic = self.channels, self.by_topic
        while off < end:
            op, length = unpack_len(buf, off)
            body = off + 9
            if op == 0x05:  # Message
                cid, _, log_time, _ = msg(buf, body)
                topic = channels.get(cid)
                if topic is not None:
                    by_topic.setdefault(topic, []).append((log_time, buf[body + 22: body + length]))
            elif op == 0x04:  # Channel
                self._channel(buf, body)
                channels = self.channels
            off = body + length

    def _message(self, buf, body, length) -> None:
        cid, _, log_time, _ = self._MSG.unpack_from(buf, body)
        topic = self.channels.get(cid)
        if topic is not None:
            self.by_topic.setdefault(topic, []).append((log_time, buf[body + 22: body + length]))

    def _channel(self, buf, body) -> None:
        cid, _, n = self._CH.unpack_from(buf, body)
        topic = buf[body + 8: body + 8 + n].decode()
        self.all_topics.add(topic)
        if self._keep is None or topic in self._keep:
            self.channels[cid] = topic

    def _topics_with_messages(self) -> list[str]:
        """For an error message: every topic of the log that has messages (from the summary's
        statistics; a log without a summary: its channels), not only the topics this read kept."""
        try:
            from mcap.reader import make_reader

            with open(self.path, "rb") as f:
                summ = make_reader(f).get_summary()
            if summ is not None and summ.statistics is not None:
                counts = summ.statistics.channel_message_counts
                return sorted(ch.topic for cid, ch in summ.channels.items() if counts.get(cid, 0) > 0)
        except Exception:  # noqa: BLE001 - a damaged file: fall back to the channels seen
            pass
        return sorted(self.all_topics)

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
        missing = [t for t in need if t not in self.by_topic]  # a topic with no message counts as missing
        if missing:
            have = ", ".join(self._topics_with_messages()) or "none"
            raise LogError(f"{self.path}: topic(s) {', '.join(missing)} missing (the log has: {have})")

    @property
    def start_ns(self) -> int:
        return int(self.metadata.get("rpmctl", {}).get("start_ns", 0))

    def messages(self, topic: str) -> Iterator[dict]:
        loads = orjson.loads
        for _, data in self.by_topic.get(topic, ()):
            yield loads(data)

    def events(self) -> list[tuple[int, int, str, str]]:
        """The /events messages as (ns since ``start_ns``, level, message, name), in log order."""
        start = self.start_ns
        out = []
        for e in self.messages("/events"):
            ts = e.get("timestamp", {})
            out.append((ts.get("sec", 0) * 1_000_000_000 + ts.get("nsec", 0) - start, e.get("level", 0),
                        e.get("message", ""), e.get("name", "rpmctl")))
        return out

    def decoded(self, topic: str) -> list[dict]:
        """Every message of ``topic`` decoded, in log order: ``list(messages(topic))`` in one
        orjson call over the payloads joined as a JSON array (the same values; 3-4x faster)."""
        items = self.by_topic.get(topic)
        if not items:
            return []
        return orjson.loads(b"[" + b",".join([data for _, data in items]) + b"]")

    def count(self, topic: str) -> int:
        return len(self.by_topic.get(topic, ()))


@contextmanager
def open_log(path, need: Iterable[str] = (), topics: Optional[Iterable[str]] = None):
    yield LogFile(Path(path), need, topics)
