"""The reader: cut and corrupted logs give back everything before the damage, never raise, never hang."""

from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from companion.measurements import BaroSample, Frame, ImuSample
from companion.record import LogError, ReadMode, Recorder, Severity, log_info, read_log
from companion.record.reader import MAGIC, LogIterator

CHUNK_S = 0.5


@dataclass(frozen=True)
class ChunkSpan:
    """One chunk of a log, as its summary's index and its records say."""

    start: int
    end: int  # offset just past the chunk record
    messages: int
    first_ns: int
    last_ns: int


def chunk_spans(path: Path) -> list[ChunkSpan]:
    """The chunks of a complete log (its summary holds the statistics too) in file order."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        out = []
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(ci.chunk_start_offset + 9)
            n = sum(isinstance(r, Message) for r in breakup_chunk(Chunk.read(ReadDataStream(f))))
            end = ci.chunk_start_offset + ci.chunk_length
            out.append(ChunkSpan(ci.chunk_start_offset, end, n, ci.message_start_time, ci.message_end_time))
    return out


@dataclass(frozen=True)
class _Golden:
    data: bytes
    messages: list[tuple[str, int, bytes]]
    chunks: list[ChunkSpan]
    data_end: int  # offset where the data section ends (after the last chunk and its indexes)


def _write_flight(path: Path, seconds: float = 3.0) -> None:
    image = np.random.default_rng(1).integers(0, 256, (24, 32), dtype=np.uint8)
    with Recorder(path, chunk_duration_s=CHUNK_S) as rec:
        rec.write_config("d_star_m: 2.0\n", 0)
        for k in range(round(200 * seconds)):
            t_ns = k * 5_000_000
            rec.write_imu(ImuSample(t_ns / 1e9, np.array([0.1, 0.0, k * 1e-3]), np.zeros(3)), t_ns)
            if k % 4 == 0:
                rec.write_frame(Frame(0, t_ns / 1e9, image, k), t_ns)
                rec.write_baro(BaroSample(t_ns / 1e9, 101_325.0 - k, 20.0), t_ns)
                rec.write_telemetry({"k": k, "beta": 0.1}, t_ns)
            if k % 200 == 0:
                rec.write_event("tick", f"second {k // 200}", t_ns, Severity.INFO)


def _raw(path: Path) -> list[tuple[str, int, bytes]]:
    return [(m.topic, m.log_time_ns, m.data) for m in LogIterator(path).raw()]


@pytest.fixture(scope="module")
def golden(tmp_path_factory: pytest.TempPathFactory) -> _Golden:
    path = tmp_path_factory.mktemp("golden") / "flight.mcap"
    _write_flight(path)
    messages = _raw(path)
    out = chunk_spans(path)
    assert sum(c.messages for c in out) == len(messages)
    assert all(c.last_ns - c.first_ns <= CHUNK_S * 1e9 for c in out)  # time-bounded chunks
    data_end = out[-1].end
    return _Golden(path.read_bytes(), messages, out, data_end)


def test_that_a_complete_log_is_read_through_its_index(golden: _Golden, tmp_path: Path) -> None:
    path = tmp_path / "ok.mcap"
    path.write_bytes(golden.data)
    log = read_log(path)
    assert len(list(log)) == len(golden.messages)
    assert log.status.complete and log.status.mode is ReadMode.INDEXED and log.status.stopped_at is None


@pytest.mark.slow
def test_that_a_log_cut_at_random_offsets_recovers_everything_but_the_last_chunk(
    golden: _Golden, tmp_path: Path
) -> None:
    rng = random.Random(5)
    size = len(golden.data)
    cuts = sorted({rng.randrange(0, size) for _ in range(150)} | {0, 3, 8, 9, 20, size - 1, size - 8})
    path = tmp_path / "cut.mcap"
    worst_lost_s = 0.0
    for cut in cuts:
        path.write_bytes(golden.data[:cut])
        log = read_log(path)
        got = [(m.topic, m.log_time_ns, m.data) for m in log.raw()]
        whole = [c for c in golden.chunks if c.end <= cut]
        expected = sum(c.messages for c in whole)
        assert got == golden.messages[:expected], f"cut at {cut}"
        assert log.status.recovered
        if cut >= len(MAGIC):
            assert log.status.stopped_at is not None and log.status.stopped_at <= cut
        # what is lost is the chunk the cut fell in: at most CHUNK_S of data
        partial = [c for c in golden.chunks if c.start < cut < c.end]
        if partial and got:
            worst_lost_s = max(worst_lost_s, (partial[0].last_ns - got[-1][1]) / 1e9)
        if cut >= golden.data_end:
            assert len(got) == len(golden.messages)
    print(f"\n{len(cuts)} cuts: worst data lost {worst_lost_s:.3f} s (chunk_duration_s = {CHUNK_S})")
    assert worst_lost_s <= CHUNK_S + 0.005


@pytest.mark.slow
def test_that_corrupted_bytes_never_raise_and_give_back_a_clean_prefix(
    golden: _Golden, tmp_path: Path
) -> None:
    rng = random.Random(6)
    path = tmp_path / "bad.mcap"
    full = len(golden.messages)
    for trial in range(120):
        data = bytearray(golden.data)
        where = sorted(rng.randrange(len(MAGIC), len(data)) for _ in range(rng.randint(1, 4)))
        for w in where:
            data[w] = (data[w] + rng.randint(1, 255)) % 256
        path.write_bytes(bytes(data))
        log = read_log(path)
        got = [(m.topic, m.log_time_ns, m.data) for m in log.raw()]
        assert got == golden.messages[: len(got)], f"trial {trial}: damage at {where} gave wrong data"
        before = sum(c.messages for c in golden.chunks if c.end <= where[0])
        assert len(got) >= before, f"trial {trial}: lost data before the damage at {where[0]}"
        if where[0] >= golden.data_end:
            assert len(got) == full
        assert len(got) == full or log.status.stopped_at is not None


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=2000))
def test_that_random_bytes_after_the_magic_never_raise(tmp_path: Path, junk: bytes) -> None:
    path = tmp_path / "fuzz.mcap"
    path.write_bytes(MAGIC + junk)
    log = read_log(path)
    list(log)
    assert log.status.file_size == len(MAGIC) + len(junk)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(min_value=8, max_value=10_000), st.binary(min_size=1, max_size=64))
def test_that_bytes_spliced_into_a_log_never_raise(
    golden: _Golden, tmp_path: Path, at: int, junk: bytes
) -> None:
    path = tmp_path / "splice.mcap"
    path.write_bytes(golden.data[:at] + junk + golden.data[at:])
    got = [(m.topic, m.log_time_ns, m.data) for m in LogIterator(path).raw()]
    assert got == golden.messages[: len(got)]


def test_that_something_that_is_not_mcap_raises_log_error(tmp_path: Path) -> None:
    path = tmp_path / "notes.txt"
    path.write_text("hello, this is not a log at all\n")
    with pytest.raises(LogError, match="not an MCAP file") as info:
        read_log(path)
    assert info.value.offset == 0 and str(path) in str(info.value)
    with pytest.raises(LogError, match="cannot open"):
        read_log(tmp_path / "missing.mcap")
    with pytest.raises(LogError):
        log_info(tmp_path)  # a directory


def test_that_an_empty_file_is_an_empty_recovered_log(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    path.write_bytes(b"")
    log = read_log(path)
    assert list(log) == [] and log.status.recovered


def test_that_log_info_reports_channels_rates_events_and_gaps(tmp_path: Path) -> None:
    path = tmp_path / "info.mcap"
    with Recorder(path) as rec:
        rec.write_config("x: 1\n", 0)
        for k in range(1000):  # 5 s of IMU at 200 Hz with a 0.3 s hole at 2 s
            t_ns = k * 5_000_000
            if 2.0 <= t_ns / 1e9 < 2.3:
                continue
            rec.write_imu(ImuSample(t_ns / 1e9, np.zeros(3), np.zeros(3)), t_ns)
            if k % 10 == 0:
                rec.write_baro(BaroSample(t_ns / 1e9, 101_000.0, 15.0), t_ns)
        rec.write_event("engaged", "following terrain", 1_000_000_000, Severity.INFO)
        rec.write_event("guard", "camera stale", 2_100_000_000, Severity.WARNING)
    info = log_info(path)
    assert info.complete
    assert info.duration_s == pytest.approx(4.995)
    channels = {c.topic: c for c in info.channels}
    imu = channels["/imu"]
    assert imu.schema_name == "companion.ImuSample"
    assert imu.messages == 1000 - 60
    assert imu.nominal_period_s == pytest.approx(0.005)
    assert imu.rate_hz == pytest.approx(940 / 4.995 * (939 / 940), rel=1e-3)
    assert len(imu.gaps) == 1 and imu.gaps[0].duration_s == pytest.approx(0.305)
    assert channels["/baro"].gap_count == 1 and channels["/config"].messages == 1
    assert [(e.event.kind, e.t_ns) for e in info.events] == [
        ("engaged", 1_000_000_000),
        ("guard", 2_100_000_000),
    ]

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    recovered = log_info(cut)
    assert not recovered.complete and recovered.status.stopped_at is not None
