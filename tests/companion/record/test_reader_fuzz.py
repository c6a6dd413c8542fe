"""Fuzzing the log reader: a damaged log raises only ``LogError``, never hangs, keeps all before the damage.

The fuzzers drive ``read_log``/``LogIterator.raw`` and ``log_info`` (what ``companion log`` and the
replay use) on a real small log written by ``Recorder`` (zstd chunks of 0.3 s), damaged by byte
flips, insertions, deletions and truncations anywhere. Every message of a chunk that ends before the
first damaged byte must come back, in order, and nothing that was not written may come out.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from companion.measurements import BaroSample, ImuSample
from companion.record import LogError, Recorder, Severity, log_info, read_log
from companion.record.reader import MAGIC, LogIterator
from tests.conftest import fuzz_settings


@dataclass(frozen=True)
class _Log:
    data: bytes
    messages: list[tuple[str, int, bytes]]
    chunk_ends: list[tuple[int, int]]  # (offset just past the chunk, messages up to and including it)


@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> _Log:
    path = tmp_path_factory.mktemp("log") / "small.mcap"
    with Recorder(path, chunk_duration_s=0.3) as rec:
        rec.write_config("d_star_m: 2.0\n", 0)
        for k in range(200):
            t_ns = k * 5_000_000
            rec.write_imu(ImuSample(t_ns / 1e9, np.array([0.1, 0.0, k * 1e-3]), np.zeros(3)), t_ns)
            if k % 5 == 0:
                rec.write_baro(BaroSample(t_ns / 1e9, 101_325.0 - k, 20.0), t_ns)
            if k % 50 == 0:
                rec.write_event("tick", f"k {k}", t_ns, Severity.INFO)
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    indexes = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    messages = [(m.topic, m.log_time_ns, m.data) for m in LogIterator(path).raw()]
    ends: list[tuple[int, int]] = []
    total = 0
    for ci in indexes:
        total += _count(path, ci.chunk_start_offset)
        ends.append((ci.chunk_start_offset + ci.chunk_length, total))
    assert total == len(messages) and len(ends) >= 3
    return _Log(path.read_bytes(), messages, ends)


def _count(path: Path, chunk_offset: int) -> int:
    """Messages in the chunk record at ``chunk_offset``."""
    with path.open("rb") as f:
        f.seek(chunk_offset + 9)  # past the record's opcode and length
        return sum(isinstance(r, Message) for r in breakup_chunk(Chunk.read(ReadDataStream(f))))


_EDITS = st.lists(
    st.one_of(
        st.tuples(st.just("flip"), st.integers(0, 2**20), st.integers(1, 255)),
        st.tuples(st.just("insert"), st.integers(0, 2**20), st.binary(min_size=1, max_size=16)),
        st.tuples(st.just("delete"), st.integers(0, 2**20), st.integers(1, 64)),
        st.tuples(st.just("truncate"), st.integers(0, 2**20)),
    ),
    min_size=1,
    max_size=4,
)


def _damage(data: bytes, edits: list[tuple[Any, ...]]) -> tuple[bytes, int]:
    """``data`` with ``edits`` applied, and the offset of the first byte that differs (or the old end)."""
    out = bytearray(data)
    for edit in edits:
        i = edit[1] % (len(out) + 1)
        if edit[0] == "flip" and i < len(out):
            out[i] ^= edit[2]
        elif edit[0] == "insert":
            out[i:i] = edit[2]
        elif edit[0] == "delete":
            del out[i : i + edit[2]]
        elif edit[0] == "truncate":
            del out[i:]
    differ = (k for k, (a, b) in enumerate(zip(data, out, strict=False)) if a != b)
    first = next(differ, min(len(data), len(out)))
    return bytes(out), first


def _read(path: Path) -> tuple[list[tuple[str, int, bytes]], Any] | None:
    """The raw messages and the status, None if the file was refused with a LogError."""
    try:
        log = read_log(path)
    except LogError:
        return None
    try:
        got = [(m.topic, m.log_time_ns, m.data) for m in log.raw()]
    except LogError:
        return None
    return got, log.status


@pytest.mark.slow
@fuzz_settings(ci_examples=200)
@given(_EDITS)
@example([("truncate", 0)])
@example([("flip", 3, 1)])  # the magic: refused with a LogError
@example([("insert", 8, b"\x00" * 9)])  # a zero-length record of opcode 0 after the magic
def test_that_a_damaged_log_gives_back_every_message_before_the_damage_and_nothing_else(
    small_log: _Log, tmp_path_factory: pytest.TempPathFactory, edits: list[tuple[Any, ...]]
) -> None:
    data, first = _damage(small_log.data, edits)
    path = tmp_path_factory.mktemp("damaged") / "log.mcap"
    path.write_bytes(data)
    read = _read(path)
    if read is None:
        assert first < len(MAGIC), "only a damaged magic may be refused"
        return
    got, status = read
    before = max((n for end, n in small_log.chunk_ends if end <= first), default=0)
    assert got[:before] == small_log.messages[:before], f"lost data before the damage at byte {first}"
    written = set(small_log.messages)
    assert all(m in written for m in got), "a message that was never written came out"
    if data != small_log.data:
        assert len(got) == len(small_log.messages) or status.recovered
    info = log_info(path)  # the summary tool takes the same bytes
    assert info.status.messages == status.messages


@fuzz_settings(ci_examples=60)
@given(st.binary(min_size=1, max_size=64), st.integers(0, 2**20))
def test_that_junk_inside_a_log_never_raises_and_keeps_what_precedes_it(
    small_log: _Log, tmp_path_factory: pytest.TempPathFactory, junk: bytes, where: int
) -> None:
    at = len(MAGIC) + where % (len(small_log.data) - len(MAGIC))
    data = small_log.data[:at] + junk + small_log.data[at:]
    path = tmp_path_factory.mktemp("junk") / "log.mcap"
    path.write_bytes(data)
    read = _read(path)
    assert read is not None
    got, _ = read
    before = max((n for end, n in small_log.chunk_ends if end <= at), default=0)
    assert got[:before] == small_log.messages[:before]
