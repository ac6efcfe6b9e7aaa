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
import threading
from typing import Any, Generic, TypeVar

#: Size (bytes) a frame whose payload is an already decoded sample is counted as.
SAMPLE_BYTES = 64


F = TypeVar("F")


def payload_bytes(payload: Any) -> int:
    """The bytes a payload is counted as (len of bytes / text, else SAMPLE_BYTES)."""
    if isinstance(payload, bytes | bytearray | memoryview | str):
        return len(payload)
    return SAMPLE_BYTES


class FrameQueue(Generic[F]):
    """Multi-producer, single-consumer FIFO bounded in frames and payload bytes.

    ``get`` / ``get_nowait`` / ``qsize`` / ``empty`` behave as those of
    :class:`queue.SimpleQueue` (``queue.Empty`` when nothing comes).
    """

    def __init__(self, max_frames: int, max_bytes: int) -> None:
        if max_frames < 1 or max_bytes < 1:
            raise ValueError("FrameQueue needs max_frames >= 1 and max_bytes >= 1")
        self.max_frames = max_frames
        self.max_bytes = max_bytes
        # SimpleQueue (C, no Condition objects: a put/get pair costs 0.1 us, not 1.3
        # us) of (frame, size); the lock keeps the byte count and the bounds
        self._q: queue.SimpleQueue[tuple[F, int]] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._bytes = 0

    @property
    def nbytes(self) -> int:
        """Payload bytes queued now."""
        return self._bytes

    def qsize(self) -> int:
        return self._q.qsize()

    def empty(self) -> bool:
        return self._q.empty()

    def put(self, frame: F, size: int) -> int:
        """Queue a frame of ``size`` payload bytes; returns how many of the oldest
        were dropped to keep both bounds (the new one is always kept: the caller
        refuses a frame larger than max_bytes before it comes here)."""
        q = self._q
        dropped = 0
        with self._lock:
            while q.qsize() >= self.max_frames or (
                    self._bytes + size > self.max_bytes and self._bytes > 0):
                try:
                    self._bytes -= q.get_nowait()[1]
                except queue.Empty:  # the consumer took it meanwhile
                    break
                dropped += 1
            self._bytes += size
            q.put_nowait((frame, size))
        return dropped

    def _took(self, item: tuple[F, int]) -> F:
        with self._lock:
            self._bytes -= item[1]
        return item[0]

    def get_nowait(self) -> F:
        return self._took(self._q.get_nowait())

    def get(self, timeout: float | None = None) -> F:
        """The oldest frame, waiting at most ``timeout`` s for one (queue.Empty)."""
        return self._took(self._q.get(timeout=timeout))
