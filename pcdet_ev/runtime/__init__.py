"""Running Ev-3DOD on a live stream: `StreamingDetector` (frames, events, boxes at any t)."""

from .event_buffer import LATE_POLICIES, EventBuffer, EventStreamStats
from .streaming_detector import StreamingDetector

__all__ = ["LATE_POLICIES", "EventBuffer", "EventStreamStats", "StreamingDetector"]
