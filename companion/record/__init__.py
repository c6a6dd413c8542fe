"""Flight recording: MCAP schemas, the crash-safe recorder, and the reader with its recovery path."""

from companion.record.reader import (
    ChannelInfo,
    Gap,
    LogInfo,
    LogIterator,
    RawMessage,
    ReadMode,
    ReadStatus,
    TimedEvent,
    log_info,
    read_log,
)
from companion.record.schemas import (
    ConfigRecord,
    Direction,
    EventRecord,
    LogError,
    LogRecord,
    MavlinkRecord,
    RecordValue,
    Severity,
    TelemetryRecord,
)
from companion.record.writer import CompressionType, Recorder, RecorderState, RecorderStatus

__all__ = [
    "ChannelInfo",
    "CompressionType",
    "ConfigRecord",
    "Direction",
    "EventRecord",
    "Gap",
    "LogError",
    "LogInfo",
    "LogIterator",
    "LogRecord",
    "MavlinkRecord",
    "RawMessage",
    "ReadMode",
    "ReadStatus",
    "RecordValue",
    "Recorder",
    "RecorderState",
    "RecorderStatus",
    "Severity",
    "TelemetryRecord",
    "TimedEvent",
    "log_info",
    "read_log",
]
