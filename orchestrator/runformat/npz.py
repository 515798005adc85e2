"""Reading a cycle's `loads.npz` from its bytes, fast: `audit` reads every cycle's samples, and np.load's zip and
header parsing (Python's zipfile and ast) costs more than the samples themselves. Only the layouts this project
writes are parsed here (np.savez's stored members for format 1, `loads.to_npz`'s deflated zip64 members for format
2); anything else goes to np.load, so any valid .npz still reads.
"""

from __future__ import annotations

import io
import math
import re
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np

class _NotPlain(Exception):
    """An .npz this reader does not handle itself (compressed, structured dtypes, ...): np.load reads it."""


_NPY_HEADER = re.compile(r"\{'descr': '([<>|=][a-zA-Z]\d*)', 'fortran_order': (True|False), "
                         r"'shape': \(([\d, ]*)\), \}")


def _npy(buf: memoryview) -> np.ndarray:
    if bytes(buf[:6]) != b"\x93NUMPY":
        raise _NotPlain("not an .npy member")
    if buf[6] == 1:
        hlen, start = struct.unpack_from("<H", buf, 8)[0], 10
    else:
        hlen, start = struct.unpack_from("<I", buf, 8)[0], 12
    head = re.match(_NPY_HEADER, bytes(buf[start:start + hlen]).decode("latin1"))
    if head is None:
        raise _NotPlain("unusual .npy header")
    dtype = np.dtype(head.group(1))
    shape = tuple(int(x) for x in head.group(3).split(",") if x.strip())
    count = math.prod(shape)
    arr = np.frombuffer(buf, dtype, count=count, offset=start + hlen)
    return arr.reshape(shape, order="F" if head.group(2) == "True" else "C")


def read_npz(src: Path | bytes, names: tuple[str, ...] | None = None, *, check_crc: bool = True
             ) -> dict[str, np.ndarray]:
    """The arrays of an .npz as np.savez or `loads.to_npz` write it (stored or deflated members, zip64
    local headers), parsed straight
    from its bytes (`src`: a path, or the file's bytes). Every member's CRC-32 is checked (a flipped bit anywhere is
    damage) unless `check_crc` is False, which a caller may pass when the file's SHA-256 already matched the one
    recorded at its commit (the bytes are the writer's own); only the members in `names` are parsed. np.load parses
    the zip directory and every .npy header with Python's zipfile and ast, which costs more than reading the
    samples; anything of another layout goes to np.load. Raises zipfile.BadZipFile on damage."""
    data = src if isinstance(src, (bytes, bytearray)) else Path(src).read_bytes()
    buf = memoryview(data)
    out: dict[str, np.ndarray] = {}
    pos = 0
    try:
        while True:
            head = buf[pos:pos + 30]
            if len(head) < 30 or head[:4] != b"PK\x03\x04":
                break
            flag, method, _, _, crc, csize, _, nlen, xlen = struct.unpack_from("<HHHHIIIHH", head, 6)
            if method not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED) or flag & 0x08:
                raise _NotPlain("another compression or a data descriptor")
            meta = bytes(buf[pos + 30:pos + 30 + nlen + xlen])
            pos += 30 + nlen + xlen
            name, extra = meta[:nlen].decode(), meta[nlen:]
            if csize == 0xFFFFFFFF:
                if extra[:2] != b"\x01\x00":
                    raise _NotPlain("zip64 sizes not where expected")
                csize = struct.unpack_from("<Q", extra, 12)[0]
            key = name.removesuffix(".npy")
            member = buf[pos:pos + csize]
            pos += csize
            if len(member) != csize:
                raise zipfile.BadZipFile(f"{name}: truncated ({len(member)} of {csize} bytes)")
            wanted = names is None or key in names
            if method == zipfile.ZIP_DEFLATED and (wanted or check_crc):
                try:
                    member = memoryview(zlib.decompress(member, -15))
                except zlib.error as e:
                    raise zipfile.BadZipFile(f"{name}: does not inflate ({e})") from e
            if check_crc and zlib.crc32(member) != crc:
                raise zipfile.BadZipFile(f"Bad CRC-32 for {name}")
            if wanted:
                out[key] = _npy(member)
        if not out:
            raise _NotPlain("no stored members")
    except (_NotPlain, struct.error, UnicodeDecodeError, ValueError, TypeError):
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files if names is None or k in names}
    return out


