"""``companion log info`` and ``companion log recover`` on complete, gapped, cut and bad logs."""

from __future__ import annotations

import json
import random
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from companion.cli import main
from companion.control.setpoint import AttitudeSetpoint
from companion.logtools import RECOVERY_METADATA, describe, format_report, recover, report_json
from companion.measurements import Frame, ImuSample
from companion.record import Recorder, Severity, log_info
from companion.record.reader import LogIterator
from tests.companion.record.test_reader import ChunkSpan, chunk_spans

CHUNK_S = 0.5  # the Recorder's default chunk duration (the daemon's record.chunk_duration_s)
T0_NS = 7_000_000_000
SECONDS = 4.0
GAP_FROM_S, GAP_TO_S = 2.0, 2.5  # telemetry and IMU silent here (a stalled core)


def _in_gap(k: int) -> bool:
    return GAP_FROM_S <= k / 200 < GAP_TO_S


def _write(path: Path, seconds: float = SECONDS, gap: bool = True) -> None:
    image = np.random.default_rng(2).integers(0, 256, (24, 32), dtype=np.uint8)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    with Recorder(path, chunk_duration_s=CHUNK_S) as rec:
        rec.write_config("law: {v_star_m_s: 0.3, d_star_m: 1.5}\n", T0_NS)
        rec.write_event("engaged", "at start; heading 0.0°", T0_NS + 500_000_000)
        for k in range(round(200 * seconds)):
            t_s = k / 200
            t_ns = T0_NS + k * 5_000_000
            if gap and _in_gap(k):
                continue
            rec.write_imu(ImuSample(t_s, np.zeros(3), np.zeros(3)), t_ns)
            if k % 8 == 0:
                rec.write_frame(Frame(0, t_s, image, k), t_ns)
                rec.write_telemetry({"guard": "ok", "pseudo_distance_m": 1.5, "apertures": []}, t_ns)
            if k % 4 == 0:
                rec.write_setpoint(AttitudeSetpoint(q, 0.4, False, False), t_ns)
        rec.write_event("guard", "hold on stale_camera", T0_NS + 2_100_000_000, Severity.WARNING)


@dataclass(frozen=True)
class _Golden:
    data: bytes
    messages: list[tuple[str, int, bytes]]
    chunks: list[ChunkSpan]
    summary_start: int  # a cut at or after this leaves the whole data section (and its DATA_END)


@pytest.fixture(scope="module")
def golden(tmp_path_factory: pytest.TempPathFactory) -> _Golden:
    path = tmp_path_factory.mktemp("logtools") / "flight.mcap"
    _write(path, gap=False)
    chunks = chunk_spans(path)
    messages = [(m.topic, m.log_time_ns, m.data) for m in LogIterator(path).raw()]
    data = path.read_bytes()
    footer = len(data) - 8 - 29  # footer record: opcode, length, summary_start, summary_offset_start, crc
    (summary_start,) = struct.unpack_from("<Q", data, footer + 9)
    return _Golden(data, messages, chunks, summary_start)


def _messages(path: Path) -> list[tuple[str, int, bytes]]:
    with path.open("rb") as f:
        reader = make_reader(f)
        return [(c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=False)]


def test_that_log_info_lists_channels_counts_rates_and_finds_the_injected_gap(tmp_path: Path) -> None:
    path = tmp_path / "gap.mcap"
    _write(path)
    report = describe(path)
    assert report.complete and report.damage is None
    channels = {c.topic: c for c in report.info.channels}
    kept = [k for k in range(round(200 * SECONDS)) if not _in_gap(k)]
    setpoints = [k for k in kept if k % 4 == 0]
    assert channels["/imu"].messages == len(kept)
    assert channels["/telemetry"].messages == len([k for k in kept if k % 8 == 0])
    rate = (len(setpoints) - 1) / ((setpoints[-1] - setpoints[0]) / 200)  # (n − 1) over the span
    assert channels["/setpoint"].rate_hz == pytest.approx(rate) and 40.0 < rate < 50.0
    assert channels["/imu"].nominal_period_s == pytest.approx(0.005, rel=0.15)
    assert channels["/telemetry"].nominal_period_s == pytest.approx(0.04, rel=0.2)  # the gap is in the mean
    assert channels["/imu"].first_ns == T0_NS and channels["/imu"].last_ns == T0_NS + 3_995_000_000
    for topic in ("/imu", "/telemetry", "/setpoint", "/camera/0/image"):
        (g,) = channels[topic].gaps
        assert (g.start_ns - T0_NS) / 1e9 == pytest.approx(GAP_FROM_S, abs=0.05)
        assert g.duration_s == pytest.approx(GAP_TO_S - GAP_FROM_S, abs=0.1)
    text = format_report(report)
    assert "complete" in text and "damage: none" in text and "hold on stale_camera" in text
    assert "/imu" in text and f" {len(kept)} " in text and "gaps (silences over 5×" in text
    data = report_json(report)
    by_topic = {c["topic"]: c for c in data["channels"]}
    assert by_topic["/events"]["gap_count"] == 0 and by_topic["/config"]["period_s"] is None  # aperiodic
    assert by_topic["/imu"]["gaps"][0]["start_s"] == pytest.approx(GAP_FROM_S, abs=0.05)
    assert [e["kind"] for e in data["events"]] == ["engaged", "guard"]
    assert data["duration_s"] == pytest.approx(3.995)


def test_that_small_jitter_is_no_gap_at_five_periods(tmp_path: Path) -> None:
    path = tmp_path / "jitter.mcap"
    rng = np.random.default_rng(4)
    with Recorder(path) as rec:
        for k in range(1000):
            t_ns = k * 5_000_000 + int(rng.integers(0, 8_000_000))  # up to 1.6 periods late
            rec.write_imu(ImuSample(t_ns / 1e9, np.zeros(3), np.zeros(3)), t_ns)
    channel = describe(path).info.channels[0]
    assert channel.gap_count == 0
    assert log_info(path).channels[0].gap_count > 0  # the reader's default (2×) is stricter


def test_that_samples_logged_in_bursts_on_arrival_have_no_gaps_but_a_stall_is_one(tmp_path: Path) -> None:
    path = tmp_path / "bursts.mcap"
    with Recorder(path) as rec:  # 200 Hz IMU arriving four at a time every 20 ms, stalled 0.2 s at 3 s
        for burst in range(250):
            arrival_ns = burst * 20_000_000 + (200_000_000 if burst >= 150 else 0)
            for j in range(4):
                t_ns = arrival_ns + j * 50_000  # 50 µs apart inside a burst
                rec.write_imu(ImuSample(t_ns / 1e9, np.zeros(3), np.zeros(3)), t_ns)
    (imu,) = describe(path).info.channels
    assert imu.nominal_period_s == pytest.approx(0.005, rel=0.05)  # not the 50 µs inside a burst
    assert [round((g.start_ns / 1e9), 2) for g in imu.gaps] == [2.98]
    assert imu.gaps[0].duration_s == pytest.approx(0.22, abs=0.001)


def test_that_the_log_info_command_prints_text_and_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "gap.mcap"
    _write(path)
    assert main(["log", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "/telemetry" in out and "companion.Telemetry" in out and "engaged" in out
    assert main(["log", "info", "--json", "--gap-factor", "50", str(path)]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["complete"] and data["gap_factor"] == 50
    by_topic = {c["topic"]: c for c in data["channels"]}
    assert by_topic["/telemetry"]["gap_count"] == 0  # 0.5 s is 12.5 telemetry periods
    assert by_topic["/imu"]["gap_count"] == 1  # and 100 IMU periods


@pytest.mark.slow
def test_that_a_log_cut_at_random_bytes_recovers_everything_but_the_last_chunk(
    golden: _Golden, tmp_path: Path
) -> None:
    rng = random.Random(11)
    size = len(golden.data)
    cuts = sorted({rng.randrange(9, size) for _ in range(30)} | {size - 1, golden.summary_start + 3})
    cut_path, out = tmp_path / "cut.mcap", tmp_path / "recovered.mcap"
    worst_lost_s = 0.0
    for cut in cuts:
        cut_path.write_bytes(golden.data[:cut])
        recovery = recover(cut_path, out)
        got = _messages(out)  # mcap's own reader opens the copy through its summary
        with out.open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(got) == recovery.messages
        if got:  # the channels are in the first chunk: all of them come back with it
            assert {c.topic for c in summary.channels.values()} >= {"/imu", "/telemetry", "/baro", "/events"}
        assert metadata[RECOVERY_METADATA]["source_complete"] == "false"
        assert log_info(out).complete
        whole = sum(c.messages for c in golden.chunks if c.end <= cut)
        assert got == golden.messages[: len(got)], f"cut at {cut}"
        assert len(got) >= whole, f"cut at {cut}: lost a whole chunk"
        d = recovery.damage
        assert d is not None and d.offset is not None and d.offset <= cut
        assert d.bytes_unread == cut - d.offset
        partial = [c for c in golden.chunks if c.start < cut < c.end]
        if partial:
            assert d.data_lost
            last = got[-1][1] if got else T0_NS
            worst_lost_s = max(worst_lost_s, (partial[0].last_ns - last) / 1e9)
            if cut - partial[0].start >= 9 + 16:  # the damaged chunk's header survived: it says what is lost
                span = d.lost_span_ns
                assert span == (partial[0].first_ns, partial[0].last_ns)
        if cut >= golden.summary_start:
            assert len(got) == len(golden.messages) and not d.data_lost
    assert worst_lost_s <= CHUNK_S + 0.01


def test_that_recovering_a_complete_log_copies_it_whole(golden: _Golden, tmp_path: Path) -> None:
    src, out = tmp_path / "ok.mcap", tmp_path / "copy.mcap"
    src.write_bytes(golden.data)
    recovery = recover(src, out)
    assert recovery.was_complete and recovery.damage is None
    assert _messages(out) == golden.messages
    assert "nothing lost" in recovery.format()


def test_that_log_info_says_where_a_cut_log_is_damaged_and_what_is_lost(
    golden: _Golden, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    widest = max(golden.chunks[1:-1], key=lambda c: c.end - c.start)
    start, end, first_ns, last_ns = widest.start, widest.end, widest.first_ns, widest.last_ns
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(golden.data[: (start + end) // 2])
    report = describe(cut)
    assert not report.complete and report.damage is not None
    assert report.damage.offset == start and report.damage.data_lost
    data = report_json(report)
    assert data["damage"]["offset"] == start and data["damage"]["lost_to_ns"] == last_ns
    assert data["damage"]["lost_from_ns"] == first_ns and 0.0 < data["damage"]["lost_s"] <= CHUNK_S + 0.01
    assert main(["log", "info", str(cut)]) == 0
    out = capsys.readouterr().out
    assert "RECOVERED" in out and f"reading stopped at byte {start}" in out and "lost: the chunk" in out
    out_path = tmp_path / "fixed.mcap"
    assert main(["log", "recover", str(cut), str(out_path)]) == 0
    said = capsys.readouterr().out
    assert f"wrote {out_path}" in said and "complete" in said and f"byte {start}" in said


def test_that_bad_files_are_one_clear_error_and_the_source_is_never_overwritten(
    golden: _Golden, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"GARBAGE!" * 100)
    for argv, says in (
        (["log", "info", str(tmp_path / "missing.mcap")], "cannot open"),
        (["log", "info", str(garbage)], "not an MCAP file"),
        (["log", "recover", str(garbage), str(tmp_path / "x.mcap")], "not an MCAP file"),
        (["log", "info", str(tmp_path)], "cannot open"),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert says in err and "Traceback" not in err
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(golden.data[: len(golden.data) // 2])
    assert main(["log", "recover", str(cut), str(cut)]) == 2
    assert "another file" in capsys.readouterr().err
    assert cut.read_bytes() == golden.data[: len(golden.data) // 2]
    assert main(["log", "recover", str(cut), str(tmp_path / "no" / "such" / "dir.mcap")]) == 2
    assert "cannot write the recovered log" in capsys.readouterr().err
    assert not list(tmp_path.glob(".*.part"))
    with pytest.raises(SystemExit):
        main(["log", "info", "--gap-factor", "0.5", str(cut)])
