"""The episode's raw log: every message as it came off the network, appended to disk while recording.

Why a log first and HDF5 second: an append-only file survives a SIGKILL or a full disk with
everything up to its last complete record intact, and nothing else in the dataset is touched.
The aligned HDF5 episode is built from it when the episode closes (or later, by
``tripilot episodes recover``).

Format (little-endian)::

    b"TPLOG\\x01\\n"
    record*:  <u32 body_len> <u32 key_len> <i64 t_recv_ns> <u32 crc32(body)>  body = key bytes + payload

Keys starting with ``#`` are the recorder's own JSON records (``#meta`` at the start, ``#clock``
with offset estimates, ``#stop`` at a clean end). A truncated or corrupt tail (the process was
killed mid-write) ends reading there; everything before it is good.

:class:`LogWriter` is fed from Zenoh callback threads and writes from its own thread, reaching the
OS every ``flush_s`` and the platter (fsync) every ``fsync_s``: a SIGKILL loses at most what was
queued in the last ``flush_s``; a power cut at most ``fsync_s``. Any OSError (ENOSPC, EIO, EROFS)
stops the writer and is reported through ``error``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

log = logging.getLogger(__name__)

MAGIC = b"TPLOG\x01\n"
_REC = struct.Struct("<IIqI")
MAX_RECORD_BYTES = 16 * 1024 * 1024

#: Opens the log file; tests swap it to inject a full disk.
Opener = Callable[[Path], BinaryIO]


def _default_open(path: Path) -> BinaryIO:
    return open(path, "xb", buffering=0)


def encode_record(key: str, t_recv_ns: int, payload: bytes) -> bytes:
    k = key.encode()
    body = k + payload
    return _REC.pack(len(body), len(k), t_recv_ns, zlib.crc32(body)) + body


@dataclass(frozen=True)
class Record:
    key: str
    t_recv_ns: int
    offset: int  # of the payload in the file
    payload: bytes  # empty when skipped
    length: int  # of the payload
    crc: int  # of key + payload


def read_log(path: Path, *, with_payload: Callable[[str], bool] | None = None) -> Iterator[Record]:
    """Every complete, intact record of ``path``, in order; stops quietly at a torn or corrupt tail.

    ``with_payload(key)`` false skips reading that record's payload (its offset is still given), so
    an index of camera frames costs no image copies. The CRC is only checked when the payload is read.
    """
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise ValueError(f"{path}: not a tripilot raw log (bad magic)")
        pos = len(MAGIC)
        size = os.fstat(f.fileno()).st_size
        while True:
            head = f.read(_REC.size)
            if len(head) < _REC.size:
                return
            body_len, key_len, t_ns, crc = _REC.unpack(head)
            if key_len > body_len or body_len > MAX_RECORD_BYTES or pos + _REC.size + body_len > size:
                return
            key_b = f.read(key_len)
            try:
                key = key_b.decode()
            except UnicodeDecodeError:
                return
            off = pos + _REC.size + key_len
            n = body_len - key_len
            if with_payload is None or with_payload(key):
                payload = f.read(n)
                if len(payload) < n or zlib.crc32(key_b + payload) != crc:
                    return
            else:
                f.seek(n, os.SEEK_CUR)
                payload = b""
            yield Record(key, t_ns, off, payload, n, crc)
            pos = off + n


def read_payload(f: BinaryIO, offset: int, length: int) -> bytes:
    f.seek(offset)
    return f.read(length)


class LogWriter:
    """Appends records to one file from a thread of its own; see the module docstring."""

    def __init__(
        self,
        path: Path,
        *,
        flush_s: float = 0.25,
        fsync_s: float = 1.0,
        max_queue_bytes: int = 512 * 1024 * 1024,
        opener: Opener | None = None,
        on_error: Callable[[OSError], None] | None = None,
    ) -> None:
        self.path = path
        self.flush_s = flush_s
        self.fsync_s = fsync_s
        self.max_queue_bytes = max_queue_bytes
        self._on_error = on_error
        self._q: queue.SimpleQueue[tuple[str, int, bytes] | None] = queue.SimpleQueue()
        self._queued = 0
        self._lock = threading.Lock()
        self.error: OSError | None = None
        self.bytes_written = 0
        self.records = 0
        self.dropped: dict[str, int] = {}
        self._end = len(MAGIC)  # where the next record will start
        self._f = (opener or _default_open)(path)  # raises at once if the folder is unwritable
        try:
            self._f.write(MAGIC)
        except OSError:
            self._f.close()
            raise
        self._closed = False
        self._thread = threading.Thread(target=self._main, name=f"log-{path.name}", daemon=True)
        self._thread.start()

    def append(self, key: str, t_recv_ns: int, payload: bytes, *, droppable: bool = False, tally: str = "") -> int:
        """Queue one record; its payload's offset in the file, or -1 if refused.

        Refused: the writer failed or is closed, or a ``droppable`` record would take the queue past
        ``max_queue_bytes`` (counted in ``dropped`` under ``tally`` or the key). Records reach the file in
        the order their offsets were given out (both happen under one lock).
        """
        if self.error is not None or self._closed:
            return -1
        n = len(payload)
        k = len(key.encode())
        with self._lock:
            if droppable and self._queued + n > self.max_queue_bytes:
                name = tally or key
                self.dropped[name] = self.dropped.get(name, 0) + 1
                return -1
            self._queued += n
            offset = self._end + _REC.size + k
            self._end = offset + n
            self._q.put((key, t_recv_ns, payload))
        return offset

    def durable_end(self) -> int:
        """Where the file's written part ends: a record whose payload ends before it can be read back."""
        return len(MAGIC) + self.bytes_written

    def append_json(self, key: str, t_recv_ns: int, obj: Any) -> int:
        return self.append(key, t_recv_ns, json.dumps(obj, sort_keys=True).encode())

    def _main(self) -> None:
        buf = bytearray()
        last_flush = last_sync = time.monotonic()
        done = False
        while not done:
            try:
                item = self._q.get(timeout=self.flush_s / 2)
            except queue.Empty:
                item = ()  # type: ignore[assignment]
            if item is None:
                done = True
            elif item:
                key, t_ns, payload = item
                buf += encode_record(key, t_ns, payload)
                with self._lock:
                    self._queued -= len(payload)
                self.records += 1
            now = time.monotonic()
            if buf and (done or len(buf) >= 4 << 20 or now - last_flush >= self.flush_s):
                if not self._write(bytes(buf)):
                    return
                buf.clear()
                last_flush = now
            if done or now - last_sync >= self.fsync_s:
                try:
                    os.fsync(self._f.fileno())
                except OSError as exc:
                    self._fail(exc)
                    return
                last_sync = now

    def _write(self, data: bytes) -> bool:
        view = memoryview(data)
        try:
            while view:
                n = self._f.write(view)
                if n is None or n <= 0:
                    raise OSError("short write")
                view = view[n:]
                self.bytes_written += n
        except OSError as exc:
            self._fail(exc)
            return False
        return True

    def _fail(self, exc: OSError) -> None:
        self.error = exc
        log.error("recorder: writing %s failed: %s; recording stops", self.path, exc)
        if self._on_error is not None:
            try:
                self._on_error(exc)
            except Exception:
                log.exception("recorder: error handler failed")

    def close(self, timeout_s: float = 30.0) -> None:
        """Write what is queued, fsync and close (waits for the thread)."""
        if self._closed:
            return
        self._closed = True
        self._q.put(None)
        self._thread.join(timeout_s)
        with contextlib.suppress(OSError):
            self._f.close()
