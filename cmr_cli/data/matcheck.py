"""A structure check of MATLAB v5/v7 ``.mat`` files, run before scipy reads one.

scipy's compiled reader crashes the process on some malformed files (found by fuzzing),
and a compressed element can expand to far more memory than the file's size. So
:func:`check_mat_structure` walks the file first: every element's tag, type and size is
checked against the format (miMATRIX arrays of the classes an annotation file holds:
cell, struct, char, numeric), compressed elements are decompressed in bounded chunks and
counted against a limit, and no array data is kept in memory.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

from ..errors import CmrError

__all__ = ["MAX_MAT_BYTES", "check_mat_structure"]

MAX_MAT_BYTES = 4 << 30  # refuse larger annotation files before reading them

_MI_DATA = {1, 2, 3, 4, 5, 6, 7, 9, 12, 13, 16, 17, 18}  # miINT8 ... miUTF32 (no 8, 10, 11: reserved)
_MI_MATRIX, _MI_COMPRESSED = 14, 15
_MX_CLASSES = set(range(1, 16)) - {5}  # cell, struct, object, char, numeric; not sparse, function, opaque
_MAX_DEPTH = 64
_CHUNK = 1 << 20


class _BadMat(Exception):
    """The file is not a well-formed MATLAB v5/v7 file; the message says why."""


class _TooLarge(Exception):
    """The compressed elements expand to more than the limit."""


class _FileSrc:
    def __init__(self, f, pos: int):
        self.f, self.pos = f, pos
        f.seek(pos)

    def read(self, n: int) -> bytes:
        b = self.f.read(n)
        if len(b) != n:
            raise _BadMat("the file ends inside an element")
        self.pos += n
        return b

    def skip(self, n: int) -> None:
        self.pos += n
        self.f.seek(self.pos)


class _ZlibSrc:
    """The decompressed bytes of one miCOMPRESSED element, read in bounded chunks."""

    def __init__(self, f, start: int, length: int, budget: list):
        """``budget``: ``[bytes left]``, shared by every compressed element of the file."""
        self.f, self.left, self.pos, self.budget = f, length, 0, budget
        f.seek(start)
        self.z = zlib.decompressobj()
        self.buf = bytearray()

    def _more(self) -> bool:
        if self.z.unconsumed_tail:
            data = self.z.unconsumed_tail
        elif self.left > 0 and not self.z.eof:
            data = self.f.read(min(_CHUNK, self.left))
            self.left -= len(data)
            if not data:
                self.left = 0
        else:
            return False
        try:
            out = self.z.decompress(data, _CHUNK)
        except zlib.error as e:
            raise _BadMat(f"corrupt compressed data ({e})") from None
        self.budget[0] -= len(out)
        if self.budget[0] < 0:
            raise _TooLarge
        self.buf += out
        return bool(out) or bool(self.z.unconsumed_tail) or (self.left > 0 and not self.z.eof)

    def read(self, n: int) -> bytes:
        while len(self.buf) < n:
            if not self._more():
                raise _BadMat("compressed data ends inside an element")
        b = bytes(self.buf[:n])
        del self.buf[:n]
        self.pos += n
        return b

    def skip(self, n: int) -> None:
        while n > 0:
            if not self.buf and not self._more():
                raise _BadMat("compressed data ends inside an element")
            k = min(n, len(self.buf))
            del self.buf[:k]
            n -= k
            self.pos += k


def _element(src, end: int | None, depth: int, e: str, want: bool = False):
    """Check one element at ``src.pos``; returns ``(mdtype, data or None)``."""
    tag = src.read(8)
    u0, u1 = struct.unpack(e + "II", tag)
    if u0 >> 16:  # small data element: type and size in the first word, data in the second
        n, t = u0 >> 16, u0 & 0xFFFF
        if n > 4 or t not in _MI_DATA:
            raise _BadMat(f"malformed small element (type {t}, {n} bytes)")
        return t, tag[4:4 + n]
    t, n = u0, u1
    if end is not None and src.pos + n > end:
        raise _BadMat("an element runs past the end of the array holding it")
    if t == _MI_MATRIX:
        _matrix(src, src.pos + n, depth + 1, e)
        return t, None
    if t not in _MI_DATA:
        raise _BadMat(f"unknown element type {t}")
    pad = (-n) % 8
    if end is not None and src.pos + n + pad > end:
        raise _BadMat("an element runs past the end of the array holding it")
    if want and n <= 1 << 16:
        data = src.read(n)
        src.skip(pad)
        return t, data
    src.skip(n + pad)
    return t, None


def _ints(t: int, data: bytes | None, e: str) -> list[int]:
    if t not in (5, 6) or data is None or len(data) % 4:
        raise _BadMat("malformed array dimensions or field-name length")
    return list(struct.unpack(f"{e}{len(data) // 4}{'i' if t == 5 else 'I'}", data))


def _matrix(src, end: int, depth: int, e: str) -> None:
    """Check the content of one miMATRIX element (``src.pos`` up to ``end``)."""
    if depth > _MAX_DEPTH:
        raise _BadMat("arrays nested too deeply")
    if src.pos == end:
        return  # an empty matrix
    t, n = struct.unpack(e + "II", src.read(8))
    if (t, n) != (6, 8) or src.pos + 8 > end:
        raise _BadMat("malformed array flags")
    flags = struct.unpack(e + "II", src.read(8))[0]
    mc = flags & 0xFF
    if flags & 0x800:
        raise _BadMat("holds complex numbers, which an annotation file does not")
    if mc not in _MX_CLASSES:
        raise _BadMat(f"holds a MATLAB value of class {mc} (a sparse matrix, object, function handle or the "
                      "like), which an annotation file does not")
    dims = _ints(*_element(src, end, depth, e, want=True), e)
    if not dims or len(dims) > 32 or min(dims) < 0:
        raise _BadMat("malformed array dimensions")
    count = 1
    for d in dims:
        count *= d
    tn, _ = _element(src, end, depth, e, want=False)  # the name
    if tn not in (1, 16):
        raise _BadMat("malformed array name")
    if mc in (1, 2, 3):  # cell, struct, object: every element needs at least one 8-byte tag
        per = 1
        if mc != 1:
            if mc == 3:
                _element(src, end, depth, e)  # class name
            fnl = _ints(*_element(src, end, depth, e, want=True), e)
            tf, names = _element(src, end, depth, e, want=True)
            if len(fnl) != 1 or fnl[0] <= 0 or names is None or tf != 1:
                raise _BadMat("malformed struct field names")
            per = len(names) // fnl[0]
        if count * per * 8 > end - src.pos:
            raise _BadMat(f"an array declares {count} elements, more than the file holds")
    kinds = []
    while src.pos < end:
        if end - src.pos < 8:
            raise _BadMat("element sizes are inconsistent")
        kinds.append(_element(src, end, depth, e)[0])
    if src.pos != end:
        raise _BadMat("element sizes are inconsistent")
    if mc >= 4 and (len(kinds) != 1 or kinds[0] == _MI_MATRIX):  # char and numeric: one data element
        raise _BadMat("an array's data is malformed")
    if mc < 4 and any(k != _MI_MATRIX for k in kinds):  # cell, struct, object: arrays only
        raise _BadMat("a cell or struct holds something other than arrays")


def check_mat_structure(path: str | os.PathLike, what: str = "MATLAB file", max_bytes: int = MAX_MAT_BYTES) -> None:
    """Check that ``path`` is a well-formed MATLAB v5/v7 file before scipy reads it.

    Every element's type and size are checked against the format, without reading the data
    into memory (compressed elements are decompressed in bounded chunks and counted).

    Raises:
        CmrError: not a v5/v7 .mat file (v4 and v7.3/HDF5 are refused with a hint), a
            malformed element, MATLAB objects, or more than ``max_bytes`` once
            decompressed.
    """
    p = Path(path)
    budget = [max_bytes]
    try:
        with open(p, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(128)
            if len(head) >= 4 and 0 in head[:4]:  # how scipy tells a v4 file
                raise _BadMat("not a MATLAB v5/v7 file (v4 files cannot hold the struct arrays needed)")
            if len(head) < 128:
                raise _BadMat("too short for a MATLAB file")
            endian = {b"IM": "<", b"MI": ">"}.get(head[126:128])
            if endian is None:
                raise _BadMat("no MATLAB v5 header")
            major = head[125] if endian == "<" else head[124]
            if major == 2:
                raise CmrError(f"{what} is a MATLAB v7.3 (HDF5) file, which cannot be read: save it with "
                               "save(..., '-v7')", p)
            if major != 1:
                raise _BadMat(f"unknown MATLAB file version {major}")
            if any(b not in (0, 0x20) for b in head[116:124]):
                raise _BadMat("it holds a MATLAB subsystem (objects), which an annotation file does not")
            pos = 128
            while pos < size:
                if size - pos < 8:
                    raise _BadMat("the file ends inside an element")
                src = _FileSrc(f, pos)
                t, n = struct.unpack(endian + "II", src.read(8))
                if pos + 8 + n > size:
                    raise _BadMat("the file ends inside an element")
                if t == _MI_MATRIX:
                    _matrix(src, pos + 8 + n, 1, endian)
                elif t == _MI_COMPRESSED:
                    z = _ZlibSrc(f, pos + 8, n, budget)
                    ti, ni = struct.unpack(endian + "II", z.read(8))
                    if ti != _MI_MATRIX:
                        raise _BadMat("a compressed element does not hold an array")
                    _matrix(z, 8 + ni, 1, endian)
                else:
                    raise _BadMat(f"a top-level element of type {t} is not an array")
                pos += 8 + n
    except _TooLarge:
        raise CmrError(f"{what} expands to more than {max_bytes / 2**30:g} GiB when decompressed; "
                       "refused (a damaged or hostile file?)", p) from None
    except _BadMat as e:
        raise CmrError(f"cannot read {what}: corrupt or not a MATLAB .mat file ({e})", p) from None
    except OSError as e:
        raise CmrError(f"cannot read {what}: {e.strerror or e}", p) from e
