"""Fuzzing the config loader: any file gives a config or a ``ConfigError`` naming the file, never a traceback.

The fuzzers drive ``load_config`` (the daemon's entry) with random YAML documents, random text and
bytes, the shipped configs (configs/*.yaml) with bytes flipped, inserted and deleted, the shipped
configs with one field replaced by a random value, deeply nested documents and alias bombs.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import example, given
from hypothesis import strategies as st

from companion.config import CompanionConfig, load_config
from companion.errors import ConfigError
from tests.conftest import fuzz_settings

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = sorted((ROOT / "configs").glob("*.yaml"))
SHIPPED_BYTES = [p.read_bytes() for p in SHIPPED]

_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.floats(),
    st.text(max_size=20),
    st.sampled_from(("px4", "ardupilot", "down", "heading", "multi_aperture", "udpin://0.0.0.0:1")),
)
_keys = st.one_of(
    st.text(max_size=12),
    st.integers(),
    st.sampled_from(("vehicle", "cameras", "apertures", "law", "autopilot", "engage", "guard", "record")),
)
documents = st.recursive(
    _scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(_keys, inner, max_size=5)),
    max_leaves=30,
)


def _load_bytes(tmp_path: Path, data: bytes) -> CompanionConfig | ConfigError:
    """``load_config`` of a file holding ``data``: the config, or the ConfigError (anything else fails)."""
    path = tmp_path / "fuzz.yaml"
    path.write_bytes(data)
    try:
        return load_config(path)
    except ConfigError as exc:
        assert str(path) in str(exc), exc  # the message names the file
        assert exc.__traceback__ is not None and "Traceback" not in str(exc)
        return exc


@pytest.mark.slow
@fuzz_settings(ci_examples=150)
@given(documents)
def test_that_a_random_yaml_document_gives_a_config_or_a_config_error(
    tmp_path_factory: pytest.TempPathFactory, doc: Any
) -> None:
    _load_bytes(tmp_path_factory.mktemp("doc"), yaml.safe_dump(doc).encode())


@fuzz_settings(ci_examples=100)
@given(st.one_of(st.binary(max_size=300), st.text(max_size=300).map(str.encode)))
@example(b"\xff\xfe\x00")  # not UTF-8 (nor any text): found by this fuzzer, a raw UnicodeDecodeError
@example(b"vehicle: \x80\n")
@example(b"\x00")
def test_that_random_bytes_give_a_config_error_naming_the_file(
    tmp_path_factory: pytest.TempPathFactory, data: bytes
) -> None:
    _load_bytes(tmp_path_factory.mktemp("bytes"), data)


_EDITS = st.lists(
    st.one_of(
        st.tuples(st.just("flip"), st.integers(0, 10_000), st.integers(1, 255)),
        st.tuples(st.just("insert"), st.integers(0, 10_000), st.binary(min_size=1, max_size=8)),
        st.tuples(st.just("delete"), st.integers(0, 10_000), st.integers(1, 40)),
        st.tuples(st.just("truncate"), st.integers(0, 10_000)),
    ),
    min_size=1,
    max_size=5,
)


@fuzz_settings(ci_examples=150)
@given(st.sampled_from(range(len(SHIPPED_BYTES))), _EDITS)
@example(0, [("flip", 0, 0x80)])  # a non-UTF-8 byte in a shipped config (the UnicodeDecodeError)
def test_that_a_mutated_shipped_config_gives_a_config_or_a_config_error(
    tmp_path_factory: pytest.TempPathFactory, which: int, edits: list[tuple[Any, ...]]
) -> None:
    data = bytearray(SHIPPED_BYTES[which])
    for edit in edits:
        if not data:
            break
        i = edit[1] % len(data)
        if edit[0] == "flip":
            data[i] ^= edit[2]
        elif edit[0] == "insert":
            data[i:i] = edit[2]
        elif edit[0] == "delete":
            del data[i : i + edit[2]]
        else:
            del data[i:]
    _load_bytes(tmp_path_factory.mktemp("mutated"), bytes(data))


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every key path of a loaded document."""
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


SHIPPED_DOCS = [yaml.safe_load(b) for b in SHIPPED_BYTES]


@pytest.mark.slow
@fuzz_settings(ci_examples=150)
@given(st.data())
def test_that_one_field_of_a_shipped_config_replaced_by_anything_is_named_when_refused(
    tmp_path_factory: pytest.TempPathFactory, data: st.DataObject
) -> None:
    which = data.draw(st.sampled_from(range(len(SHIPPED_DOCS))))
    doc = yaml.safe_load(SHIPPED_BYTES[which])  # a fresh copy
    path = data.draw(st.sampled_from(_paths(SHIPPED_DOCS[which])))
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = data.draw(documents)
    got = _load_bytes(tmp_path_factory.mktemp("field"), yaml.safe_dump(doc).encode())
    if isinstance(got, ConfigError):
        top = str(path[0])
        # a refusal names the section (or field) it is about, or is a cross-check naming its fields
        assert top in str(got) or got.field == "" or "apertures" in str(got) or "vehicle" in str(got), got


@pytest.mark.slow
@pytest.mark.parametrize(
    "text",
    [
        "[" * 100_000,
        "{a: " * 50_000,
        "".join(f"{' ' * i}a:\n" for i in range(3_000)),
        "- " * 50_000 + "1",
        "&a [*a]",
        "!!python/object/apply:os.system ['true']",
    ],
    ids=["flow_list", "flow_map", "block_map", "block_list", "self_alias", "python_tag"],
)
def test_that_deeply_nested_or_unsafe_yaml_is_a_config_error(tmp_path: Path, text: str) -> None:
    """Found by these tests: nesting beyond Python's recursion limit escaped as a RecursionError."""
    t0 = time.process_time()  # this process's CPU: what a blow-up costs, whatever else runs
    got = _load_bytes(tmp_path, text.encode())
    assert isinstance(got, ConfigError)
    assert time.process_time() - t0 < 5.0


def _bomb(levels: int = 9) -> str:
    """The billion laughs: 9 levels of 9 aliases, 9^9 leaves if expanded."""
    lines = ['l0: &l0 "lol"']
    for i in range(1, levels + 1):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    "where",
    [
        "bomb: *l9",
        "vehicle: *l9",
        "cameras: *l9",
        "cameras: [{name: a, source: b, width_px: 64, height_px: 64, hfov_deg: 60, distortion: *l9}]",
        "apertures: [{camera: a, direction: *l9}]",
    ],
)
def test_that_an_alias_bomb_is_refused_in_bounded_time(tmp_path: Path, where: str) -> None:
    shipped = SHIPPED_BYTES[0].decode()
    t0 = time.process_time()
    got = _load_bytes(tmp_path, (shipped + "\n" + _bomb() + where + "\n").encode())  # later keys win
    assert isinstance(got, ConfigError)
    assert time.process_time() - t0 < 5.0
