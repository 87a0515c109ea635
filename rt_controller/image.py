"""The controller's process image: every contract symbol's bytes in one shared-memory block.

The 2 ms loop process and the ADS server process attach the same
``multiprocessing.shared_memory`` block by name. Layout::

    0   u64  status sequence (seqlock: odd while the loop writes GVL_Twin.stStatus)
    8   u64  loop heartbeat, CLOCK_MONOTONIC ns of the loop's last cycle
    16  u64  server heartbeat, CLOCK_MONOTONIC ns of the server's last client request
    24  ...  reserved up to HEADER_SIZE
    64  the symbols of shared.ads_contract at their offsets (IMAGE_SIZE bytes)

Ownership keeps it lock-free: each symbol has one writer (``Access`` in the contract: the
client's symbols are written only by the server on a client's request, the others only by the
loop). Rings are single-producer/single-consumer: the producer writes records before it
advances the index, the consumer reads the index before the records. The status struct is
published under the seqlock, so a reader never sees half of an update.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable
from multiprocessing import resource_tracker, shared_memory

from rt_controller.layout import overlaps_status, status_range
from shared.ads_contract import IMAGE_SIZE
from shared.errors import ContractError

HEADER_SIZE = 64
TOTAL_SIZE = HEADER_SIZE + IMAGE_SIZE
_U64 = struct.Struct("<Q")
_SEQ_OFFSET = 0
LOOP_HEARTBEAT_OFFSET = 8
SERVER_HEARTBEAT_OFFSET = 16
# The status struct's bytes in the whole block (header included).
_STATUS_START, _STATUS_END = (HEADER_SIZE + offset for offset in status_range())
SEQLOCK_MAX_RETRIES = 10_000


class ProcessImage:
    """A view of the shared block; create it in the supervisor, attach it in the workers.

    Offsets given to :meth:`read` / :meth:`write` are image offsets (the ADS index offsets),
    without the header.
    """

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool) -> None:
        if shm.size < TOTAL_SIZE:
            raise ContractError(
                f"shared memory {shm.name!r} has {shm.size} bytes, need {TOTAL_SIZE}"
            )
        self._shm = shm
        self._owner = owner
        buf = shm.buf
        assert buf is not None
        self.buf: memoryview = buf
        """The whole block, header included."""
        self.image: memoryview = buf[HEADER_SIZE:TOTAL_SIZE]
        """The symbols' bytes only: ``image[offset:offset + size]``."""

    @classmethod
    def create(cls, name: str | None = None) -> ProcessImage:
        """A new zeroed block (the supervisor owns it and unlinks it on :meth:`close`)."""
        shm = shared_memory.SharedMemory(name=name, create=True, size=TOTAL_SIZE)
        image = cls(shm, owner=True)
        image.buf[:TOTAL_SIZE] = bytes(TOTAL_SIZE)
        return image

    @classmethod
    def attach(cls, name: str) -> ProcessImage:
        """Attach an existing block by name (worker processes)."""
        shm = shared_memory.SharedMemory(name=name, create=False)
        # The supervisor owns the block. Python 3.11 registers every attach with the resource
        # tracker, which would unlink the block when this worker exits (no track=False before
        # 3.13), so take the registration back.
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
        return cls(shm, owner=False)

    @property
    def name(self) -> str:
        return self._shm.name

    def close(self) -> None:
        """Release the views; the owner also unlinks the block."""
        self.image.release()
        self.buf.release()
        self._shm.close()
        if self._owner:
            self._shm.unlink()

    # ------------------------------------------------------------------ raw access
    def read(self, offset: int, size: int) -> bytes:
        """Copy ``size`` bytes at image ``offset`` (the status struct is read consistently)."""
        if overlaps_status(offset, size):
            return self._read_with_status(offset, size)
        return bytes(self.image[offset : offset + size])

    def write(self, offset: int, data: bytes | memoryview) -> None:
        """Write ``data`` at image ``offset`` (caller checks ownership and bounds)."""
        self.image[offset : offset + len(data)] = data

    # ------------------------------------------------------------------ heartbeats
    def get_u64(self, header_offset: int) -> int:
        return int(_U64.unpack_from(self.buf, header_offset)[0])

    def set_u64(self, header_offset: int, value: int) -> None:
        _U64.pack_into(self.buf, header_offset, value)

    def u64_setter(self, header_offset: int) -> Callable[[int], None]:
        """``set_u64(header_offset, value)`` as one bound call, for a hot path (the server
        stamps its heartbeat on every request)."""
        return functools.partial(_U64.pack_into, self.buf, header_offset)

    # ------------------------------------------------------------------ status seqlock
    def publish_status(self, status_bytes: bytes | bytearray) -> None:
        """Loop side: write the whole status struct under the seqlock (one writer only)."""
        buf = self.buf
        seq = _U64.unpack_from(buf, _SEQ_OFFSET)[0]
        _U64.pack_into(buf, _SEQ_OFFSET, seq + 1)
        buf[_STATUS_START:_STATUS_END] = status_bytes
        _U64.pack_into(buf, _SEQ_OFFSET, seq + 2)

    def _read_with_status(self, offset: int, size: int) -> bytes:
        buf = self.buf
        for _ in range(SEQLOCK_MAX_RETRIES):
            s1 = _U64.unpack_from(buf, _SEQ_OFFSET)[0]
            if s1 & 1:
                continue
            data = bytes(self.image[offset : offset + size])
            if _U64.unpack_from(buf, _SEQ_OFFSET)[0] == s1:
                return data
        raise ContractError("status seqlock: writer did not finish (loop stuck mid-update?)")
