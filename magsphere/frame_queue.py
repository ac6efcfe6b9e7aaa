"""The queue between the transport threads and the processing loop.

Bounded twice: by frames (``service.queue_size``) and by payload bytes
(``service.queue_max_bytes``). A count bound alone let large payloads pile up:
10 000 frames of 60 KB (each under the 64 KiB the decoders accept) held 851 MB.
When either bound would be exceeded, the OLDEST frames are dropped (the caller
counts them as ``queue_full``) and the newest is kept; ``put`` never blocks.

A payload's size is ``len()`` of its bytes or text; a sample already decoded (the
CAN codec) is counted as :data:`SAMPLE_BYTES`.
"""

from __future__ import annotations

import queue
from typing import Any, Generic, TypeVar

#: Size (bytes) a frame whose payload is an already decoded sample is counted as.
SAMPLE_BYTES = 64


F = TypeVar("F")


def payload_bytes(payload: Any) -> int:
    """The bytes a payload is counted as (len of bytes / text, else SAMPLE_BYTES)."""
    t = type(payload)
    if t is bytes or t is str or t is bytearray or t is memoryview:
        return len(payload)
    return SAMPLE_BYTES


class FrameQueue(Generic[F]):
    """Multi-producer, single-consumer FIFO bounded in frames and payload bytes.

    Producers must be serialised by the caller (``put`` under the caller's lock:
    the service's, which it holds for its counters anyway); the one consumer
    needs no lock. ``get`` / ``get_nowait`` / ``qsize`` / ``empty`` behave as those
    of :class:`queue.SimpleQueue` (``queue.Empty`` when nothing comes).
    """

    def __init__(self, max_frames: int, max_bytes: int) -> None:
        if max_frames < 1 or max_bytes < 1:
            raise ValueError("FrameQueue needs max_frames >= 1 and max_bytes >= 1")
        self.max_frames = max_frames
        self.max_bytes = max_bytes
        # SimpleQueue (C, no Condition objects: a put/get pair costs 0.1 us, not 1.3
        # us) of (frame, size). The bytes queued are counted as three running sums,
        # each written by one side only (no lock on the consumer's side): put and
        # dropped by the producers (serialised), taken by the consumer
        self._q: queue.SimpleQueue[tuple[F, int]] = queue.SimpleQueue()
        self._put = 0
        self._dropped = 0
        self._taken = 0

    @property
    def nbytes(self) -> int:
        """Payload bytes queued now."""
        return self._put - self._dropped - self._taken

    def qsize(self) -> int:
        return self._q.qsize()

    def empty(self) -> bool:
        return self._q.empty()

    def put(self, frame: F, size: int) -> int:
        """Queue a frame of ``size`` payload bytes (callers serialise producers);
        returns how many of the oldest were dropped to keep both bounds (the new
        one is always kept: the caller refuses a frame larger than max_bytes)."""
        q = self._q
        put = self._put + size
        if q.qsize() < self.max_frames and put - self._dropped - self._taken <= self.max_bytes:
            self._put = put  # the usual case: room for it
            q.put_nowait((frame, size))
            return 0
        dropped = 0
        while q.qsize() >= self.max_frames or (
                self._put - self._dropped - self._taken + size > self.max_bytes):
            try:
                self._dropped += q.get_nowait()[1]
            except queue.Empty:  # the consumer took it meanwhile
                break
            dropped += 1
        self._put += size
        q.put_nowait((frame, size))
        return dropped

    def get_nowait(self) -> F:
        frame, size = self._q.get_nowait()
        self._taken += size
        return frame

    def get(self, timeout: float | None = None) -> F:
        """The oldest frame, waiting at most ``timeout`` s for one (queue.Empty)."""
        frame, size = self._q.get(timeout=timeout)
        self._taken += size
        return frame
