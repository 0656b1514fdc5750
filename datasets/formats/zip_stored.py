"""A ZIP64 archive of stored (uncompressed) members whose data is written in place.

``numpy.savez`` writes an ``.npz`` through :mod:`zipfile`, which takes each member's bytes in
order, one member after the other. A stream of flow columns grows all its columns at once, so
:class:`~pcaflow.datasets.formats.flow_file.FlowFileWriter` writes each column's rows straight
to its place in the final file and this module writes the archive's structure around them:
the local header before each member (:func:`local_header_bytes` reserves its room) and, after
the last member, the central directory and the ZIP64 end records (PKWARE APPNOTE 6.3: §4.3.7
local header, §4.3.12 central header, §4.3.14-16 end records, §4.5.3 ZIP64 extra field). Every
member carries its sizes in a ZIP64 extra field, as ``zipfile`` writes with ``force_zip64``,
so any member may exceed 4 GiB. :mod:`zipfile` and ``numpy.load`` read the result.
"""

from __future__ import annotations

import os
import struct
from typing import NamedTuple

_LOCAL = struct.Struct("<IHHHHHIIIHH")
_LOCAL_ZIP64 = struct.Struct("<HHQQ")
_CENTRAL = struct.Struct("<IHHHHHHIIIHHHHHII")
_CENTRAL_ZIP64 = struct.Struct("<HHQQQ")
_END64 = struct.Struct("<IQHHIIQQQQ")
_LOCATOR64 = struct.Struct("<IIQI")
_END = struct.Struct("<IHHHHIIH")
_VERSION = 45          # 4.5: ZIP64
_MASK32 = 0xFFFFFFFF   # "see the ZIP64 extra field"
#: Modification time and date of every member: 1980-01-01 00:00, as :mod:`zipfile` stamps the
#: members ``numpy.savez`` writes, so the same columns give the same bytes.
_MTIME, _MDATE = 0, (1 << 5) | 1


class Member(NamedTuple):
    """A stored member: its name (ASCII), the offset of its local header, its data's size in
    bytes and CRC-32 (:func:`zlib.crc32`)."""

    name: str
    offset: int
    size: int
    crc: int


def local_header_bytes(name: str) -> int:
    """Bytes of a member's local header (with its ZIP64 extra field): its data starts this far
    after the member's offset."""
    return _LOCAL.size + len(name.encode("ascii")) + _LOCAL_ZIP64.size


def pwrite_all(fd: int, data, offset: int) -> None:
    """Write all of ``data`` (any contiguous buffer) at ``offset`` of ``fd``."""
    view = memoryview(data).cast("B")
    while view:
        n = os.pwrite(fd, view, offset)
        view = view[n:]
        offset += n


def write_structure(fd: int, members: list[Member], end: int) -> int:
    """Write the local header of each member at its offset (its data must already be, or be
    written, right after it) and the central directory and end records at ``end`` (after the
    last member's data); returns the archive's size (the caller truncates the file to it)."""
    mtime, mdate = _MTIME, _MDATE
    central = bytearray()
    for m in members:
        name = m.name.encode("ascii")
        local = (_LOCAL.pack(0x04034B50, _VERSION, 0, 0, mtime, mdate, m.crc, _MASK32, _MASK32,
                             len(name), _LOCAL_ZIP64.size)
                 + name + _LOCAL_ZIP64.pack(1, 16, m.size, m.size))
        pwrite_all(fd, local, m.offset)
        central += (_CENTRAL.pack(0x02014B50, _VERSION, _VERSION, 0, 0, mtime, mdate, m.crc,
                                  _MASK32, _MASK32, len(name), _CENTRAL_ZIP64.size, 0, 0, 0, 0,
                                  _MASK32)
                    + name + _CENTRAL_ZIP64.pack(1, 24, m.size, m.size, m.offset))
    n = len(members)
    end64 = end + len(central)
    tail = (bytes(central)
            + _END64.pack(0x06064B50, _END64.size - 12, _VERSION, _VERSION, 0, 0, n, n,
                          len(central), end)
            + _LOCATOR64.pack(0x07064B50, 0, end64, 1)
            + _END.pack(0x06054B50, 0, 0, min(n, 0xFFFF), min(n, 0xFFFF), _MASK32, _MASK32, 0))
    pwrite_all(fd, tail, end)
    return end + len(tail)
