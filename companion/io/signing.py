"""MAVLink link security: a signing key read from a file no one else can read, and the senders allowed.

``load_signing_key(path)`` returns the 32-byte MAVLink 2 signing key of a file holding it raw (32
bytes) or as 64 hexadecimal digits (one trailing newline allowed: what ``companion signing-key new``
writes). It refuses, with a ``ConfigError`` naming the file, a file that is missing, a symbolic
link, not a regular file, not owned by the user running the companion, readable or writable by its
group or by others, or of any other size. A path starting ``$CREDENTIALS_DIRECTORY/`` names a
systemd credential (``LoadCredential=`` in the unit): systemd hands those over root-owned, mode
0400, with a POSIX ACL giving the service's user read access (``stat`` then shows the ACL mask as
0440), so in that directory a root-owned file is taken when its ACL lets no one but this user read it.

``AllowedSender`` is one entry of ``autopilot.allowed_senders`` (``"SYSTEM/COMPONENT"`` or
``"SYSTEM/*"``); by default the link hears the autopilot's system (any component: the autopilot,
and a gimbal or camera behind it) and system 255, the ground station id of QGroundControl,
Mission Planner and ArduPilot's ``MAV_GCS_SYSID``. The key itself never goes in a message.
"""

from __future__ import annotations

import errno
import hashlib
import os
import secrets
import stat
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from companion.errors import ConfigError

KEY_BYTES = 32
GCS_SYSTEM_ID = 255  # QGroundControl, Mission Planner, ArduPilot's MAV_GCS_SYSID default
CREDENTIALS_VARIABLE = "CREDENTIALS_DIRECTORY"
KEY_FIELD = "autopilot.signing_key_file"
_READ_LIMIT = 2 * KEY_BYTES + 3  # 64 hex digits and a CR LF, and one byte to tell a longer file
_CREDENTIAL_PREFIXES = (f"${CREDENTIALS_VARIABLE}", f"${{{CREDENTIALS_VARIABLE}}}")

# POSIX ACL extended attribute (linux/posix_acl_xattr.h): a version, then (tag, perm, id) entries
_ACL_XATTR = "system.posix_acl_access"
_ACL_VERSION = 2
_ACL_USER_OBJ, _ACL_USER, _ACL_GROUP_OBJ, _ACL_GROUP, _ACL_MASK, _ACL_OTHER = 1, 2, 4, 8, 16, 32


def credential_name(path: Path) -> str | None:
    """The systemd credential a ``$CREDENTIALS_DIRECTORY/NAME`` path names, else None."""
    head, sep, rest = str(path).partition("/")
    return rest if sep and head in _CREDENTIAL_PREFIXES and rest and "/" not in rest else None


def resolve_key_path(path: Path, environ: Mapping[str, str] | None = None) -> Path:
    """``path``, with a leading ``$CREDENTIALS_DIRECTORY`` replaced by systemd's credentials directory."""
    name = credential_name(path)
    if name is None:
        return path
    directory = (os.environ if environ is None else environ).get(CREDENTIALS_VARIABLE)
    if not directory:
        raise ConfigError(
            str(path),
            KEY_FIELD,
            f"{CREDENTIALS_VARIABLE} is not set: the key comes from systemd's LoadCredential={name}:… "
            "only when the companion runs as the service",
        )
    return Path(directory) / name


def _in_credentials_directory(path: Path) -> bool:
    """Whether ``path`` is a file directly in systemd's credentials directory of this service."""
    directory = os.environ.get(CREDENTIALS_VARIABLE)
    return bool(directory) and path.parent == Path(str(directory))


def acl_readers_only(acl: bytes, uid: int) -> bool:
    """Whether a POSIX access ACL grants nothing to anyone but its owner and the named user ``uid``."""
    if len(acl) < 4 or (len(acl) - 4) % 8 or struct.unpack_from("<I", acl)[0] != _ACL_VERSION:
        return False
    for offset in range(4, len(acl), 8):
        tag, perm, who = struct.unpack_from("<HHI", acl, offset)
        if tag == _ACL_USER and (who != uid or perm & 0o2):
            return False
        if tag in (_ACL_GROUP_OBJ, _ACL_GROUP, _ACL_OTHER) and perm:
            return False
        if tag not in (_ACL_USER_OBJ, _ACL_USER, _ACL_GROUP_OBJ, _ACL_GROUP, _ACL_MASK, _ACL_OTHER):
            return False
    return True


def _credential_acl_ok(fd: int, uid: int) -> bool:
    """A systemd credential handed over by ACL: root-owned 0400 plus read access for ``uid`` alone."""
    try:
        acl = os.getxattr(fd, _ACL_XATTR)
    except OSError:
        return False
    return acl_readers_only(acl, uid)


def _check_file(path: Path, st: os.stat_result, fd: int) -> None:
    """Refuse a key file anyone but this user could read or change."""
    uid = os.geteuid()
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(str(path), KEY_FIELD, "is not a regular file")
    credential = _in_credentials_directory(path) and st.st_uid == 0
    if st.st_uid != uid and not credential:
        raise ConfigError(
            str(path),
            KEY_FIELD,
            f"is owned by uid {st.st_uid}, not by the user running the companion (uid {uid}): "
            f"chown it to that user (or run this as that user)",
        )
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o022:
        raise ConfigError(str(path), KEY_FIELD, f"is writable by its group or others (mode {mode:04o})")
    if mode & 0o077 and not (credential and mode & 0o077 == 0o040 and _credential_acl_ok(fd, uid)):
        raise ConfigError(
            str(path), KEY_FIELD, f"is readable by its group or others (mode {mode:04o}): chmod 600 it"
        )


def parse_key(data: bytes, source: str) -> bytes:
    """The key in a key file's bytes: 32 raw bytes, or 64 hex digits and at most one newline."""
    if len(data) == KEY_BYTES:
        key = data
    else:
        digits = data.removesuffix(b"\n").removesuffix(b"\r")
        try:
            key = bytes.fromhex(digits.decode("ascii")) if len(digits) == 2 * KEY_BYTES else b""
        except (UnicodeDecodeError, ValueError):
            key = b""
        if len(key) != KEY_BYTES:
            size = f"more than {_READ_LIMIT - 1}" if len(data) >= _READ_LIMIT else str(len(data))
            raise ConfigError(
                source,
                KEY_FIELD,
                f"must hold the {KEY_BYTES}-byte key, raw or as {2 * KEY_BYTES} hex digits; it holds "
                f"{size} bytes",
            )
    if not any(key):
        raise ConfigError(source, KEY_FIELD, "holds an all-zero key: make one with companion signing-key new")
    return key


def load_signing_key(path: Path) -> bytes:
    """The signing key in ``path``, after checking that no one but this user can read or change it."""
    resolved = resolve_key_path(path)
    flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC
    try:
        fd = os.open(resolved, flags)
    except FileNotFoundError:
        raise ConfigError(str(resolved), KEY_FIELD, "no such file") from None
    except PermissionError:
        raise ConfigError(
            str(resolved), KEY_FIELD, f"cannot be read by the user running the companion (uid {os.geteuid()})"
        ) from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise ConfigError(
                str(resolved), KEY_FIELD, "is a symbolic link: name the key file itself"
            ) from None
        raise ConfigError(str(resolved), KEY_FIELD, f"cannot be opened: {exc.strerror}") from None
    try:
        _check_file(resolved, os.fstat(fd), fd)
        data = os.read(fd, _READ_LIMIT)
    except OSError as exc:
        raise ConfigError(str(resolved), KEY_FIELD, f"cannot be read: {exc.strerror}") from None
    finally:
        os.close(fd)
    return parse_key(data, str(resolved))


def passphrase_key(passphrase: str) -> bytes:
    """The key MAVProxy's ``signing setup PASSPHRASE`` gives an autopilot: SHA-256 of the passphrase."""
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def write_key_file(path: Path, key: bytes | None = None) -> bytes:
    """Write a key (a new random one by default) as 64 hex digits to a new file of mode 0600; the key."""
    key = secrets.token_bytes(KEY_BYTES) if key is None else key
    if len(key) != KEY_BYTES:
        raise ConfigError(str(path), KEY_FIELD, f"a key is {KEY_BYTES} bytes")
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    except FileExistsError:
        raise ConfigError(str(path), KEY_FIELD, "exists already: not overwritten") from None
    except OSError as exc:
        raise ConfigError(str(path), KEY_FIELD, f"cannot be created: {exc.strerror}") from None
    try:
        os.fchmod(fd, 0o600)  # whatever the umask
        os.write(fd, key.hex().encode("ascii") + b"\n")
    finally:
        os.close(fd)
    return key


@dataclass(frozen=True)
class AllowedSender:
    """A MAVLink sender the link hears: a system and one of its components, or all of them (None)."""

    system_id: int
    component_id: int | None = None

    def __post_init__(self) -> None:
        """Ids in MAVLink's range."""
        if not 1 <= self.system_id <= 255:
            raise ValueError(f"system id must be in 1..255, got {self.system_id}")
        if self.component_id is not None and not 0 <= self.component_id <= 255:
            raise ValueError(f"component id must be in 0..255, got {self.component_id}")

    @classmethod
    def parse(cls, text: str) -> AllowedSender:
        """``"SYSTEM/COMPONENT"`` or ``"SYSTEM/*"`` (any component); ValueError otherwise."""
        system, sep, component = str(text).strip().partition("/")
        if not sep or not system.isdigit() or not (component == "*" or component.isdigit()):
            raise ValueError(f"expected SYSTEM/COMPONENT or SYSTEM/* (e.g. 255/*), got {text!r}")
        return cls(int(system), None if component == "*" else int(component))

    def matches(self, system_id: int, component_id: int) -> bool:
        """Whether a frame from ``system_id``/``component_id`` is this sender's."""
        return system_id == self.system_id and self.component_id in (None, component_id)

    def __str__(self) -> str:
        return f"{self.system_id}/{'*' if self.component_id is None else self.component_id}"


def default_senders(autopilot_system_id: int) -> tuple[AllowedSender, ...]:
    """The autopilot's system (any component) and the ground station's system 255."""
    return tuple(dict.fromkeys((AllowedSender(autopilot_system_id), AllowedSender(GCS_SYSTEM_ID))))


def allowed_senders(patterns: Sequence[str] | None, autopilot_system_id: int) -> tuple[AllowedSender, ...]:
    """``autopilot.allowed_senders`` parsed, or the default list when it is not given."""
    if patterns is None:
        return default_senders(autopilot_system_id)
    return tuple(AllowedSender.parse(p) for p in patterns)
