"""The emulated drive's SDO server (CiA 301 7.2.4): expedited, segmented and block
transfers, bounded and exact.

* A download initiate to an object that does not exist, or cannot be written, is
  aborted at once (0x06020000, 0x06090011, 0x06010002); a segmented or block download
  longer than the object is aborted with 0x06070012 as soon as it is, and nothing is
  kept of it: the buffer never holds more than the object's size.
* A toggle bit that does not alternate is aborted with 0x05030000 and ends the transfer.
* A segment outside a transfer (none in progress, or after its end) is answered with
  0x05040001, as is an unknown command specifier.
* Block upload and block download (with CRC-16/CCITT when both sides support it,
  sub-block sizes 1..127, retransmission from the last acknowledged segment) are served
  so a CiA 301 client's block transfers work (``canopen``'s ``open(..., block_transfer=True)``).

The server knows nothing of the drive: it reads and writes through three callables that
raise ``SdoAbortedError`` with the abort code of a refused access.
"""
from __future__ import annotations

import struct
from binascii import crc_hqx
from typing import Callable, Optional

from canopen.sdo import SdoAbortedError

from redundant_hil.protocol.cia301 import SdoAbort

MAX_BLOCK = 127  # segments per sub-block (CiA 301)
BLOCK_CRC = True  # this server computes CRCs on block transfers
CRC_ERROR = 0x05040004
INVALID_BLOCK_SIZE = 0x05040002
INVALID_SEQUENCE = 0x05040003


class SdoServer:
    """One SDO server channel. ``send(data)`` sends an 8-byte response; ``read(index,
    sub)`` returns an object's bytes; ``write(index, sub, data)`` stores them;
    ``download_size(index, sub)`` is the most bytes a download may carry (it raises the
    abort of an object that cannot be written); ``on_abort(code)`` counts the aborts sent."""

    def __init__(self, send: Callable[[bytes], None], read: Callable[[int, int], bytes],
                 write: Callable[[int, int, bytes], None], download_size: Callable[[int, int], int],
                 on_abort: Optional[Callable[[int], None]] = None):
        self._send, self._read, self._write, self._download_size = send, read, write, download_size
        self._on_abort = on_abort
        self._state: Optional[str] = None  # None, "down", "up", "block_down", "block_up"
        self._index = self._subindex = 0
        self._buffer = bytearray()
        self._limit = 0
        self._toggle = 0
        self._data = b""
        self._pos = 0
        # block transfers
        self._blksize = MAX_BLOCK
        self._crc = False
        self._seq = 0
        self._last_segment = False
        self._sent_from = 0  # block upload: data offset of this sub-block's first segment
        self._ended = False

    @property
    def in_progress(self) -> bool:
        return self._state is not None

    @property
    def buffered_bytes(self) -> int:
        return len(self._buffer)

    # ---------------------------------------------------------------- entry
    def on_request(self, data: bytes) -> None:
        """One 8-byte request frame from the client."""
        if len(data) != 8:
            return
        if self._state == "block_down" and data[0] != 0x80 and not self._ended:
            self._block_download_segment(data)
            return
        ccs = data[0] >> 5
        try:
            if ccs == 4:  # abort from the client: the transfer ends, no answer
                self._end()
            elif ccs == 1:
                self._download_initiate(data)
            elif ccs == 0:
                self._download_segment(data)
            elif ccs == 2:
                self._upload_initiate(data)
            elif ccs == 3:
                self._upload_segment(data)
            elif ccs == 6:
                self._block_download(data)
            elif ccs == 5:
                self._block_upload(data)
            else:
                self._abort_with(SdoAbort.INVALID_COMMAND_SPECIFIER, *struct.unpack_from("<HB", data, 1))
        except SdoAbortedError as exc:
            self._abort_with(exc.code, self._index, self._subindex)

    # ---------------------------------------------------------------- helpers
    def _start(self, state: str, data: bytes) -> None:
        self._index, self._subindex = struct.unpack_from("<HB", data, 1)
        self._state, self._buffer, self._toggle, self._ended = state, bytearray(), 0, False

    def _end(self) -> None:
        self._state, self._buffer, self._data, self._pos, self._ended = None, bytearray(), b"", 0, False

    def _abort_with(self, code: int, index: int, subindex: int) -> None:
        self._end()
        self._send(struct.pack("<BHBL", 0x80, index, subindex, int(code)))
        if self._on_abort is not None:
            self._on_abort(int(code))

    def _head(self, command: int) -> bytes:
        return struct.pack("<BHB", command, self._index, self._subindex)

    # ---------------------------------------------------------------- expedited / segmented download
    def _download_initiate(self, data: bytes) -> None:
        self._start("down", data)
        limit = self._download_size(self._index, self._subindex)  # aborts a missing or read-only object now
        command = data[0]
        expedited, sized = command & 0x02, command & 0x01
        if expedited:
            n = 4 - ((command >> 2) & 0x3) if sized else 4
            self._end_keep_index()
            self._write(self._index, self._subindex, data[4:4 + n])
            self._send(self._head(0x60) + bytes(4))
            return
        if sized:
            size = struct.unpack_from("<L", data, 4)[0]
            if size > limit:
                raise SdoAbortedError(SdoAbort.LENGTH_TOO_HIGH)
        self._limit = limit
        self._send(self._head(0x60) + bytes(4))

    def _end_keep_index(self) -> None:
        self._state, self._buffer = None, bytearray()

    def _download_segment(self, data: bytes) -> None:
        if self._state != "down":
            raise self._outside()
        command = data[0]
        toggle = (command >> 4) & 1
        if toggle != self._toggle:
            raise SdoAbortedError(SdoAbort.TOGGLE_NOT_ALTERNATED)
        n = (command >> 1) & 0x7
        chunk = data[1:8 - n]
        if len(self._buffer) + len(chunk) > self._limit:
            raise SdoAbortedError(SdoAbort.LENGTH_TOO_HIGH)
        self._buffer += chunk
        self._toggle ^= 1
        if command & 0x01:  # the last segment: store, then confirm
            payload = bytes(self._buffer)
            self._end_keep_index()
            self._write(self._index, self._subindex, payload)
        self._send(bytes([0x20 | (toggle << 4)]) + bytes(7))

    def _outside(self) -> SdoAbortedError:
        self._end()
        return SdoAbortedError(SdoAbort.INVALID_COMMAND_SPECIFIER)

    # ---------------------------------------------------------------- expedited / segmented upload
    def _upload_initiate(self, data: bytes) -> None:
        self._start("up", data)
        value = self._read(self._index, self._subindex)
        if len(value) <= 4:
            self._end_keep_index()
            self._send(self._head(0x43 | ((4 - len(value)) << 2)) + value.ljust(4, b"\0"))
            return
        self._data, self._pos = bytes(value), 0
        self._send(self._head(0x41) + struct.pack("<L", len(value)))

    def _upload_segment(self, data: bytes) -> None:
        if self._state != "up":
            raise self._outside()
        toggle = (data[0] >> 4) & 1
        if toggle != self._toggle:
            raise SdoAbortedError(SdoAbort.TOGGLE_NOT_ALTERNATED)
        chunk = self._data[self._pos:self._pos + 7]
        self._pos += len(chunk)
        last = self._pos >= len(self._data)
        self._toggle ^= 1
        self._send(bytes([(toggle << 4) | ((7 - len(chunk)) << 1) | int(last)]) + chunk.ljust(7, b"\0"))
        if last:
            self._end_keep_index()

    # ---------------------------------------------------------------- block download
    def _block_download(self, data: bytes) -> None:
        command = data[0]
        if command & 0x01:  # end of a block download
            if self._state != "block_down" or not self._ended:
                raise self._outside()
            unused = (command >> 2) & 0x7
            payload = bytes(self._buffer[:len(self._buffer) - unused])
            if self._crc:
                crc = struct.unpack_from("<H", data, 1)[0]
                if crc_hqx(payload, 0) != crc:
                    raise SdoAbortedError(CRC_ERROR)
            self._end_keep_index()
            self._write(self._index, self._subindex, payload)
            self._send(bytes([0xA1]) + bytes(7))
            return
        self._start("block_down", data)
        self._limit = self._download_size(self._index, self._subindex)
        if command & 0x02:
            size = struct.unpack_from("<L", data, 4)[0]
            if size > self._limit:
                raise SdoAbortedError(SdoAbort.LENGTH_TOO_HIGH)
        self._crc = bool(command & 0x04) and BLOCK_CRC
        self._blksize, self._seq = MAX_BLOCK, 0
        self._send(self._head(0xA0 | (0x04 if BLOCK_CRC else 0)) + bytes([self._blksize]) + bytes(3))

    def _block_download_segment(self, data: bytes) -> None:
        seq, last = data[0] & 0x7F, bool(data[0] & 0x80)
        if seq == self._seq + 1:
            # 7 bytes per segment: the last may carry up to 6 unused bytes (end frame's n)
            if len(self._buffer) + 7 > self._limit + 6:
                self._abort_with(SdoAbort.LENGTH_TOO_HIGH, self._index, self._subindex)
                return
            self._buffer += data[1:8]
            self._seq = seq
            if last:
                self._ended = True
        elif seq == 0 or seq > self._blksize:
            self._abort_with(INVALID_SEQUENCE, self._index, self._subindex)
            return
        # else a segment out of order: ignored, the acknowledgement asks for it again
        if seq == self._blksize or last:
            self._send(bytes([0xA2, self._seq, self._blksize]) + bytes(5))
            self._seq = 0

    # ---------------------------------------------------------------- block upload
    def _block_upload(self, data: bytes) -> None:
        sub = data[0] & 0x03
        if sub == 0:  # initiate
            self._start("block_up", data)
            value = self._read(self._index, self._subindex)
            blksize = data[4]
            if not 1 <= blksize <= MAX_BLOCK:
                raise SdoAbortedError(INVALID_BLOCK_SIZE)
            pst = data[5]
            if pst and len(value) <= pst:  # protocol switch: a normal upload
                self._state = None
                self._upload_initiate(data)
                return
            self._crc = bool(data[0] & 0x04) and BLOCK_CRC
            self._data, self._pos, self._sent_from, self._blksize = bytes(value), 0, 0, blksize
            self._send(self._head(0xC2 | (0x04 if BLOCK_CRC else 0)) + struct.pack("<L", len(value)))
            return
        if self._state != "block_up":
            raise self._outside()
        if sub == 3:  # start
            if self._pos or self._sent_from:
                raise SdoAbortedError(SdoAbort.INVALID_COMMAND_SPECIFIER)
            self._send_sub_block()
        elif sub == 2:  # acknowledgement of a sub-block
            ackseq, blksize = data[1], data[2]
            if not 1 <= blksize <= MAX_BLOCK:
                raise SdoAbortedError(INVALID_BLOCK_SIZE)
            if ackseq > MAX_BLOCK:
                raise SdoAbortedError(INVALID_SEQUENCE)
            self._sent_from = min(self._sent_from + 7 * ackseq, len(self._data))
            self._blksize = blksize
            if self._sent_from >= len(self._data) and self._last_segment:
                unused = (7 - len(self._data) % 7) % 7 if self._data else 7
                crc = crc_hqx(self._data, 0) if self._crc else 0
                self._send(struct.pack("<BH", 0xC1 | (unused << 2), crc) + bytes(5))
            else:
                self._send_sub_block()
        elif sub == 1:  # the client's end
            self._end_keep_index()
        else:
            raise SdoAbortedError(SdoAbort.INVALID_COMMAND_SPECIFIER)

    def _send_sub_block(self) -> None:
        pos = self._sent_from
        self._last_segment = False
        for seq in range(1, self._blksize + 1):
            chunk = self._data[pos:pos + 7]
            pos += len(chunk)
            last = pos >= len(self._data)
            self._send(bytes([(0x80 if last else 0) | seq]) + chunk.ljust(7, b"\0"))
            if last:
                self._last_segment = True
                break
        self._pos = pos
