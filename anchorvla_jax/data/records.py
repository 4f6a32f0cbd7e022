"""Record files without TensorFlow: TFRecord framing with its CRC32C checks, and ArrayRecord shards, each read with
the file, the byte offset or the record index in any error. `data.rlds` reads RLDS datasets through these."""

from __future__ import annotations

import os
import struct
from collections.abc import Callable, Iterator

class RldsFormatError(ValueError):
    """The dataset on disk does not match what its metadata promises (names the file, episode and field)."""


# --------------------------------------------------------------------------------------------------
# TFRecord framing (read side). Each record is: uint64 length, uint32 masked crc32c(length),
# data, uint32 masked crc32c(data). We read it ourselves so that a truncated or corrupted shard is
# reported with its byte offset instead of ending the stream early.
# --------------------------------------------------------------------------------------------------

try:  # optional C implementation; without it only the (cheap) length CRC is verified
    import google_crc32c as _google_crc32c
except ImportError:  # pragma: no cover - depends on the environment
    _google_crc32c = None

_CRC32C_TABLE = None


def _crc32c_python(data: bytes) -> int:
    global _CRC32C_TABLE
    if _CRC32C_TABLE is None:
        table = []
        for byte in range(256):
            crc = byte
            for _ in range(8):
                crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1
            table.append(crc)
        _CRC32C_TABLE = table
    crc = 0xFFFFFFFF
    for byte in data:
        crc = _CRC32C_TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


def _masked_crc32c(data: bytes, use_c: bool = True) -> int:
    crc = _google_crc32c.value(data) if (use_c and _google_crc32c is not None) else _crc32c_python(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


class RldsRecordError(RldsFormatError):
    """One record of a shard is bad while the shard's framing is intact: the records after it are readable."""


BadRecordHandler = Callable[[int, RldsRecordError], None]


def iter_tfrecord_records(path: str | os.PathLike, verify_data_crc: bool = True,
                          on_bad_record: BadRecordHandler | None = None) -> Iterator[bytes]:
    """Yields the raw records of a TFRecord file, raising RldsFormatError on truncation or corruption.

    The data CRC is verified only when `google_crc32c` is installed (a dependency of the project; pure
    Python is too slow for 1 MB episodes); the 8-byte length CRC is always verified. A record whose data
    fails its CRC has an intact length, so the next record is found: with `on_bad_record` that record is
    handed to it (record index, error) and reading goes on; a bad length or a truncation ends the shard.
    """
    path = str(path)
    file_size = os.path.getsize(path)
    with open(path, "rb") as stream:
        record_index = 0
        while True:
            offset = stream.tell()
            header = stream.read(12)
            if not header:
                return
            if len(header) < 12:
                raise RldsFormatError(
                    f"{path}: truncated TFRecord shard: record {record_index} header at byte {offset} has "
                    f"{len(header)} of 12 bytes (file size {file_size}). Re-download or re-copy this shard.")
            (length,) = struct.unpack("<Q", header[:8])
            (length_crc,) = struct.unpack("<I", header[8:])
            if _masked_crc32c(header[:8]) != length_crc:
                raise RldsFormatError(
                    f"{path}: corrupt TFRecord shard: record {record_index} at byte {offset} has a bad length "
                    "checksum. Re-download or re-copy this shard.")
            data = stream.read(length)
            footer = stream.read(4)
            if len(data) < length or len(footer) < 4:
                raise RldsFormatError(
                    f"{path}: truncated TFRecord shard: record {record_index} at byte {offset} declares "
                    f"{length} bytes but the file ends at byte {file_size}. Re-download or re-copy this shard.")
            if verify_data_crc and _google_crc32c is not None:
                if _masked_crc32c(data) != struct.unpack("<I", footer)[0]:
                    error = RldsRecordError(
                        f"{path}: corrupt TFRecord shard: record {record_index} at byte {offset} fails its "
                        "data checksum. Re-download or re-copy this shard.")
                    if on_bad_record is None:
                        raise error
                    on_bad_record(record_index, error)
                    record_index += 1
                    continue
            yield data
            record_index += 1


def iter_array_record_records(path: str | os.PathLike, on_bad_record: BadRecordHandler | None = None
                              ) -> Iterator[bytes]:
    """Yields the raw records of an ArrayRecord file, with file and record index in any error. The file's index
    locates every record, so with `on_bad_record` one that cannot be read is handed to it and reading goes on."""
    from array_record.python import array_record_module

    path = str(path)
    try:
        reader = array_record_module.ArrayRecordReader(path)
    except Exception as error:  # noqa: BLE001 - the C++ message is kept
        raise RldsFormatError(
            f"{path}: cannot open ArrayRecord shard ({error}). The file is truncated or not an ArrayRecord "
            "file; re-download or re-write it.") from error
    try:
        num_records = reader.num_records()
        for record_index in range(num_records):
            try:
                record = reader.read([record_index])[0]
            except Exception as error:  # noqa: BLE001
                bad = RldsRecordError(
                    f"{path}: cannot read record {record_index} of {num_records} ({error}). The shard is "
                    "corrupt; re-download or re-write it.")
                if on_bad_record is None:
                    raise bad from error
                on_bad_record(record_index, bad)
                continue
            yield record
    finally:
        try:
            reader.close()
        except Exception:  # noqa: BLE001 - a corrupt file also fails on close; the read error is the one to report
            pass
