"""A sequential reader of the MCAP files that :class:`~driftswarm.runtime.recorder.Recorder`
writes: records in file order, chunks decompressed, a partial last chunk tolerated."""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from typing import Any, BinaryIO

_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x02, 0x04, 0x05, 0x06
_RECORD = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQII")
_MESSAGE_HEAD = struct.Struct("<HIQQ")
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


def read_mcap(f: BinaryIO) -> Iterator[tuple[str, bytes, int, str]]:
    """Every message of an MCAP stream in file order: ``(topic, payload, log_time_ns,
    origin)``, ``origin`` the channel's ``origin`` metadata (empty if none).

    A sequential reader of the records this module writes (chunks compressed with zstd,
    lz4 or not at all, channels and messages inside or outside chunks; other records are
    skipped), one chunk in memory at a time; each chunk is decoded whole before its
    messages are given.

    Raises
    ------
    ValueError
        Not an MCAP stream, or the stream ends before its footer (a killed writer: the
        messages of every complete chunk before the cut have been given), or a record
        is malformed.
    """
    if f.read(len(_MAGIC)) != _MAGIC:
        raise ValueError("not an MCAP file (bad magic)")
    channels: dict[int, tuple[str, str]] = {}
    zstd: list[Any] = []  # the decompressor of this stream, made at its first chunk
    while True:
        head = f.read(_RECORD.size)
        if len(head) < _RECORD.size:
            raise ValueError("the file ends before its footer")
        op, length = _RECORD.unpack(head)
        if op == _OP_FOOTER:
            if len(f.read(length)) < length or f.read(len(_MAGIC)) != _MAGIC:
                raise ValueError("the file ends inside its footer")
            return
        if op not in (_OP_CHUNK, _OP_CHANNEL, _OP_MESSAGE):
            f.seek(length, os.SEEK_CUR)
            continue
        if length > _BIG_RECORD and not _fits(f, length):
            raise ValueError("a record longer than the rest of the file")
        body = f.read(length)
        if len(body) < length:
            raise ValueError("the file ends inside a record")
        if op == _OP_CHUNK:
            yield from _chunk_messages(body, channels, zstd)
        elif op == _OP_CHANNEL:
            _channel(body, channels)
        else:
            yield _message(body, channels)


_BIG_RECORD = 1 << 20
"""Records longer than this are checked against the file's size before they are read."""


def _fits(f: BinaryIO, length: int) -> bool:
    """Whether ``length`` bytes are left in ``f`` (for a stream without a size: whether
    ``length`` is within the mcap library's own record limit, 4 GiB)."""
    try:
        return f.tell() + length <= os.fstat(f.fileno()).st_size
    except (OSError, AttributeError, ValueError):
        return length <= 1 << 32


def _string(buf: bytes, at: int) -> tuple[str, int]:
    (size,) = _U32.unpack_from(buf, at)
    end = at + 4 + size
    if end > len(buf):
        raise ValueError("string past its record")
    return buf[at + 4:end].decode(), end


def _channel(body: bytes, channels: dict[int, tuple[str, str]]) -> None:
    """A channel record: its id → (topic, origin metadata)."""
    (cid,) = _U16.unpack_from(body, 0)
    topic, at = _string(body, 4)
    _encoding, at = _string(body, at)
    (size,) = _U32.unpack_from(body, at)
    at, end = at + 4, at + 4 + size
    meta: dict[str, str] = {}
    while at < end:
        key, at = _string(body, at)
        meta[key], at = _string(body, at)
    channels[cid] = (topic, meta.get("origin", ""))


def _message(body: bytes, channels: dict[int, tuple[str, str]]) -> tuple[str, bytes, int, str]:
    cid, _seq, log_time, _pub = _MESSAGE_HEAD.unpack_from(body, 0)
    topic, origin = channels[cid]  # a message before its channel: malformed
    return topic, body[_MESSAGE_HEAD.size:], log_time, origin


def _chunk_messages(body: bytes, channels: dict[int, tuple[str, str]], zstd: list[Any]
                    ) -> list[tuple[str, bytes, int, str]]:
    """The messages of one chunk record (its channel records registered on the way);
    ``zstd`` holds the stream's zstd decompressor once made."""
    *_times, raw_size, _crc, clen = _CHUNK_HEAD.unpack_from(body, 0)
    at = _CHUNK_HEAD.size
    compression = body[at:at + clen].decode()
    at += clen
    (size,) = _U64.unpack_from(body, at)
    if at + 8 + size > len(body):
        raise ValueError("chunk records past the chunk")
    packed = memoryview(body)[at + 8:at + 8 + size]
    data: bytes
    if compression == "zstd":
        if not zstd:
            import zstandard

            zstd.append(zstandard.ZstdDecompressor())
        data = zstd[0].decompress(packed, max_output_size=raw_size)
    elif compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(packed)
    elif compression:
        raise ValueError(f"unsupported chunk compression {compression!r}")
    else:
        data = bytes(packed)
    out = []
    at, end = 0, len(data)
    while at < end:
        op, length = _RECORD.unpack_from(data, at)
        at += _RECORD.size
        rec = data[at:at + length]
        if len(rec) < length:
            raise ValueError("record past its chunk")
        at += length
        if op == _OP_MESSAGE:
            out.append(_message(rec, channels))
        elif op == _OP_CHANNEL:
            _channel(rec, channels)
    return out
