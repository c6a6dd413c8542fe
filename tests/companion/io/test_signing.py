"""Signing keys and allowed senders: the key file's checks, its formats, the config fields, the commands."""

from __future__ import annotations

import hashlib
import os
import socket
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from companion.config import config_from_dict
from companion.errors import ConfigError
from companion.io.signing import (
    AllowedSender,
    acl_readers_only,
    allowed_senders,
    credential_name,
    load_signing_key,
    passphrase_key,
    resolve_key_path,
    write_key_file,
)

ROOT = Path(__file__).resolve().parents[3]
SITL = ROOT / "configs" / "sitl-ardupilot.yaml"
KEY = bytes(range(1, 33))


def key_file(tmp_path: Path, data: bytes = KEY, mode: int = 0o600, name: str = "mavlink.key") -> Path:
    """A key file holding ``data`` with ``mode``."""
    path = tmp_path / name
    path.write_bytes(data)
    path.chmod(mode)
    return path


def refusal(path: Path) -> ConfigError:
    """The error loading ``path`` gives (it must give one)."""
    with pytest.raises(ConfigError) as exc:
        load_signing_key(path)
    assert exc.value.source == str(path) and exc.value.field == "autopilot.signing_key_file"
    return exc.value


# --------------------------------------------------------------------------- the key file


@pytest.mark.parametrize(
    "data",
    [KEY, KEY.hex().encode(), KEY.hex().encode() + b"\n", KEY.hex().upper().encode() + b"\r\n"],
    ids=["raw", "hex", "hex-newline", "HEX-crlf"],
)
def test_that_a_private_key_file_loads_raw_or_as_hex(tmp_path: Path, data: bytes) -> None:
    assert load_signing_key(key_file(tmp_path, data)) == KEY


@pytest.mark.parametrize(
    ("mode", "words"),
    [
        (0o640, "readable by its group or others (mode 0640): chmod 600"),
        (0o604, "readable by its group or others (mode 0604)"),
        (0o620, "writable by its group or others (mode 0620)"),
        (0o602, "writable by its group or others"),
        (0o644, "readable by its group or others"),
    ],
)
def test_that_a_key_others_can_read_or_write_is_refused_naming_the_file(
    tmp_path: Path, mode: int, words: str
) -> None:
    path = key_file(tmp_path, mode=mode)
    assert words in str(refusal(path)) and str(path) in str(refusal(path))


def test_that_a_key_of_another_user_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = key_file(tmp_path)
    monkeypatch.setattr(os, "geteuid", lambda: path.stat().st_uid + 4242)
    assert "not by the user running the companion" in str(refusal(path))


def test_that_a_symlink_a_directory_a_fifo_a_socket_and_a_missing_file_are_refused(tmp_path: Path) -> None:
    target = key_file(tmp_path)
    link = tmp_path / "link.key"
    link.symlink_to(target)
    assert "symbolic link" in str(refusal(link))
    directory = tmp_path / "dir.key"
    directory.mkdir(mode=0o700)
    assert "not a regular file" in str(refusal(directory))
    fifo = tmp_path / "fifo.key"
    os.mkfifo(fifo, 0o600)
    assert "not a regular file" in str(refusal(fifo))  # and the open did not block on it
    with socket.socket(socket.AF_UNIX) as s:
        s.bind(str(tmp_path / "sock.key"))
        err = refusal(tmp_path / "sock.key")
    assert "cannot be opened" in str(err) or "not a regular file" in str(err)
    assert "no such file" in str(refusal(tmp_path / "missing.key"))


@pytest.mark.parametrize(
    ("data", "words"),
    [
        (KEY[:31], "holds 31 bytes"),
        (KEY + b"\n", "holds 33 bytes"),
        (KEY.hex().encode()[:-1] + b"g", "holds 64 bytes"),
        (KEY.hex().encode() + b"\n\n", "holds 66 bytes"),
        (b"", "holds 0 bytes"),
        (b"x" * 5000, "holds more than 66 bytes"),
        (bytes(32), "all-zero key"),
    ],
)
def test_that_a_key_of_the_wrong_size_or_format_is_refused_without_showing_it(
    tmp_path: Path, data: bytes, words: str
) -> None:
    message = str(refusal(key_file(tmp_path, data)))
    assert words in message
    assert KEY.hex() not in message.lower() and repr(KEY)[2:-1] not in message


def test_that_a_credential_path_is_resolved_in_systemds_credentials_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert credential_name(Path("$CREDENTIALS_DIRECTORY/signing-key")) == "signing-key"
    assert credential_name(Path("${CREDENTIALS_DIRECTORY}/signing-key")) == "signing-key"
    assert credential_name(Path("/etc/companion/mavlink.key")) is None
    assert credential_name(Path("$CREDENTIALS_DIRECTORY/a/b")) is None
    monkeypatch.delenv("CREDENTIALS_DIRECTORY", raising=False)
    with pytest.raises(ConfigError, match="CREDENTIALS_DIRECTORY is not set"):
        load_signing_key(Path("$CREDENTIALS_DIRECTORY/signing-key"))
    creds = tmp_path / "credentials"
    creds.mkdir(mode=0o500)
    key_file(creds, KEY.hex().encode() + b"\n", mode=0o400, name="signing-key")
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(creds))
    assert resolve_key_path(Path("$CREDENTIALS_DIRECTORY/signing-key")) == creds / "signing-key"
    assert load_signing_key(Path("$CREDENTIALS_DIRECTORY/signing-key")) == KEY


def acl(*entries: tuple[int, int, int]) -> bytes:
    """A ``system.posix_acl_access`` value: version 2, then (tag, perm, id) entries."""
    return struct.pack("<I", 2) + b"".join(struct.pack("<HHI", *e) for e in entries)


UNDEFINED = 0xFFFFFFFF


def test_that_only_an_acl_granting_the_service_user_alone_passes() -> None:
    """systemd's credential: root rw- (mode 0400: r--), user:companion:r--, group ---, mask r--, other ---."""
    systemd = acl((1, 4, UNDEFINED), (2, 4, 998), (4, 0, UNDEFINED), (16, 4, UNDEFINED), (32, 0, UNDEFINED))
    assert acl_readers_only(systemd, 998)
    assert not acl_readers_only(systemd, 999)  # granted to someone else
    assert not acl_readers_only(
        acl((1, 4, UNDEFINED), (2, 4, 998), (2, 4, 1000), (4, 0, UNDEFINED), (16, 4, UNDEFINED)), 998
    )
    assert not acl_readers_only(acl((1, 4, UNDEFINED), (4, 4, UNDEFINED), (32, 0, UNDEFINED)), 998)
    assert not acl_readers_only(acl((1, 4, UNDEFINED), (8, 4, 44), (16, 4, UNDEFINED)), 998)
    assert not acl_readers_only(acl((1, 4, UNDEFINED), (2, 6, 998), (16, 6, UNDEFINED)), 998)  # writable
    assert not acl_readers_only(b"\x01\x00\x00\x00", 998)  # another version
    assert not acl_readers_only(systemd[:-1], 998)


def test_that_a_root_owned_credential_passes_only_through_its_acl(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """As systemd hands it over: root-owned 0400 with an ACL, which stat shows as 0440."""
    from companion.io import signing

    creds = tmp_path / "credentials"
    creds.mkdir()
    path = key_file(creds, mode=0o440, name="signing-key")
    real_fstat = os.fstat

    def fstat_as_root(fd: int) -> Any:
        st = real_fstat(fd)
        return os.stat_result((st.st_mode, st.st_ino, st.st_dev, st.st_nlink, 0, 0, *tuple(st)[6:10]))

    monkeypatch.setattr(signing.os, "fstat", fstat_as_root)
    monkeypatch.setattr(signing.os, "geteuid", lambda: 998)
    good = acl((1, 4, UNDEFINED), (2, 4, 998), (4, 0, UNDEFINED), (16, 4, UNDEFINED), (32, 0, UNDEFINED))
    monkeypatch.setattr(signing.os, "getxattr", lambda fd, name: good)
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(creds))
    assert load_signing_key(Path("$CREDENTIALS_DIRECTORY/signing-key")) == KEY
    bad = acl((1, 4, UNDEFINED), (2, 4, 998), (4, 4, UNDEFINED), (16, 4, UNDEFINED), (32, 0, UNDEFINED))
    monkeypatch.setattr(signing.os, "getxattr", lambda fd, name: bad)
    assert "readable by its group or others (mode 0440)" in str(refusal(path))
    monkeypatch.delenv("CREDENTIALS_DIRECTORY")  # the same file elsewhere: root's, not ours
    monkeypatch.setattr(signing.os, "getxattr", lambda fd, name: good)
    assert "owned by uid 0" in str(refusal(path))


def test_that_a_new_key_file_is_private_random_and_never_overwrites(tmp_path: Path) -> None:
    old_umask = os.umask(0)  # a careless umask must not widen it
    try:
        path = tmp_path / "new.key"
        key = write_key_file(path)
    finally:
        os.umask(old_umask)
    assert path.stat().st_mode & 0o777 == 0o600
    assert path.read_bytes() == key.hex().encode() + b"\n" and load_signing_key(path) == key
    assert write_key_file(tmp_path / "other.key") != key
    with pytest.raises(ConfigError, match="exists already"):
        write_key_file(path)
    assert load_signing_key(path) == key


def test_that_a_passphrase_gives_mavproxys_key() -> None:
    assert (
        passphrase_key("correct horse battery staple")
        == hashlib.sha256(b"correct horse battery staple").digest()
    )


# --------------------------------------------------------------------------- allowed senders in the config


def sitl_config(**autopilot: Any) -> dict[str, Any]:
    d = yaml.safe_load(SITL.read_text())
    d["autopilot"].update(autopilot)
    return d


def test_that_the_default_senders_are_the_autopilots_system_and_the_gcs() -> None:
    cfg = config_from_dict(sitl_config(system_id=3))
    assert cfg.autopilot.allowed_senders is None
    assert allowed_senders(None, 3) == (AllowedSender(3), AllowedSender(255))
    assert [str(s) for s in allowed_senders(("1/1", "255/190", "7/*"), 1)] == ["1/1", "255/190", "7/*"]
    cfg = config_from_dict(sitl_config(allowed_senders=["1/1", "255/190"]))
    assert cfg.autopilot.allowed_senders == ("1/1", "255/190")


@pytest.mark.parametrize(
    ("senders", "words"),
    [
        (["1/*", "255"], "allowed_senders[1]: expected SYSTEM/COMPONENT or SYSTEM/*"),
        (["1/*", "0/1"], "allowed_senders[1]: system id must be in 1..255, got 0"),
        (["1/256"], "allowed_senders[0]: component id must be in 0..255"),
        (["1/x"], "allowed_senders[0]: expected"),
        (["255/*"], "must include the autopilot, 1/1"),
        (["1/2"], "must include the autopilot, 1/1"),
        ([], "at least 1 item"),
    ],
)
def test_that_a_bad_allow_list_is_named(senders: list[str], words: str) -> None:
    with pytest.raises(ConfigError) as exc:
        config_from_dict(sitl_config(allowed_senders=senders), "c.yaml")
    assert exc.value.field == "autopilot" or exc.value.field.startswith("autopilot.allowed_senders")
    assert words in str(exc.value), str(exc.value)


# --------------------------------------------------------------------------- the commands


def companion(
    *args: str, stdin: str = "", env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """``companion ARGS`` in a subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "companion.cli", *args],
        input=stdin,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        env=env,
    )


@pytest.mark.integration
def test_that_check_config_checks_the_key_file_as_the_daemon_does(tmp_path: Path) -> None:
    key = tmp_path / "mavlink.key"
    write_key_file(key, KEY)
    config = tmp_path / "companion.yaml"
    config.write_text(yaml.safe_dump(sitl_config(signing_key_file=str(key))))
    ok = companion("check-config", str(config))
    assert ok.returncode == 0, ok.stderr
    assert f"MAVLink signing on, key file {key} ok; senders 1/*, 255/*" in ok.stdout
    assert KEY.hex() not in ok.stdout + ok.stderr
    key.chmod(0o644)
    bad = companion("check-config", str(config))
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert f"{key}: autopilot.signing_key_file: is readable by its group or others" in bad.stderr
    config.write_text(yaml.safe_dump(sitl_config()))
    assert "MAVLink signing off" in companion("check-config", str(config)).stdout


@pytest.mark.integration
def test_that_check_config_outside_the_service_defers_a_credential(tmp_path: Path) -> None:
    config = tmp_path / "companion.yaml"
    config.write_text(yaml.safe_dump(sitl_config(signing_key_file="$CREDENTIALS_DIRECTORY/signing-key")))
    env = {k: v for k, v in os.environ.items() if k != "CREDENTIALS_DIRECTORY"}
    out = companion("check-config", str(config), env=env)
    assert out.returncode == 0, out.stderr
    assert "key from the systemd credential 'signing-key' (checked when the service starts)" in out.stdout
    creds = tmp_path / "creds"
    creds.mkdir()
    key_file(creds, KEY, mode=0o644, name="signing-key")
    out = companion("check-config", str(config), env={**env, "CREDENTIALS_DIRECTORY": str(creds)})
    assert out.returncode == 2 and "readable by its group or others" in out.stderr  # as the service: checked


@pytest.mark.integration
def test_that_signing_key_new_writes_a_private_key_or_mavproxys_from_a_passphrase(tmp_path: Path) -> None:
    out = companion("signing-key", "new", str(tmp_path / "a.key"))
    assert out.returncode == 0 and "mode 0600" in out.stdout, out.stderr
    key = load_signing_key(tmp_path / "a.key")
    assert key.hex() not in out.stdout + out.stderr
    again = companion("signing-key", "new", str(tmp_path / "a.key"))
    assert again.returncode == 2 and "exists already: not overwritten" in again.stderr
    out = companion("signing-key", "new", str(tmp_path / "b.key"), "--passphrase", stdin="hunter2 hunter2\n")
    assert out.returncode == 0, out.stderr
    assert load_signing_key(tmp_path / "b.key") == hashlib.sha256(b"hunter2 hunter2").digest()
    assert "hunter2" not in out.stdout + out.stderr
