"""Keys for message authentication: team keys and per-member key files.

A *team key* file holds either the key in hex (what `generate_key` writes: 64 hex digits and a newline) or the
raw key bytes. Contents that are entirely hex digits (surrounding whitespace ignored, even count) are read
as hex; anything else as raw bytes. A random 32-byte raw key is all hex digits with probability
(22/256)³² ≈ 10⁻³⁴, so the rule is unambiguous in practice.

A *member key file* (what `write_member_files` writes, one per member, mode 0600) is a JSON object::

    {"format": "fmpc-member-keys/1", "me": 3, "members": [0, ..., 6, 4294967040],
     "pairs": {"0": "<64 hex digits>", ...},          k_{me,j} for every other member j (messages.MemberKeys)
     "link": {"user": "m3", "password": "<32 hex digits>", "users_file": "<path>",
              "zids": {"0": "<32 hex digits>", ...}}}

`link` holds this member's Zenoh user name and password, the file of every member's credentials that a
Zenoh session checks peers against (``user:password`` lines, mode 0600): a process without them cannot open
a link to any member, and every member's Zenoh id, which the team's access-control rules of a member with a
single session name (see `zenoh_transport.zenoh_config` and `zenoh_transport.access_control`). All are
derived from the team secret, which only the launcher holds and never writes.
"""

from __future__ import annotations

import hmac
import json
import os
import secrets
import string
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from formation_mpc.errors import UsageError
from formation_mpc.runtime.messages import MIN_KEY_BYTES, MemberKeys

#: The "format" of a member key file.
MEMBER_FORMAT = "fmpc-member-keys/1"

#: Environment variable holding the team key in hex.
ENV_VAR = "FMPC_TEAM_KEY"
#: Length of the keys `generate_key` writes.
GENERATED_KEY_BYTES = 32

_HEX = frozenset(string.hexdigits)


class TeamKeyError(UsageError):
    """A team key could not be read or is unusable; the message names the source and the fix."""


def _check_length(key: bytes, source: str) -> bytes:
    if len(key) < MIN_KEY_BYTES:
        raise TeamKeyError(
            f"team key from {source} is {len(key)} bytes, need at least {MIN_KEY_BYTES}: "
            f"generate one with `formation_mpc.runtime.keys.generate_key(path)`"
        )
    return key


def _parse_file(content: bytes, source: str) -> bytes:
    stripped = content.strip()
    if stripped and len(stripped) % 2 == 0 and all(chr(c) in _HEX for c in stripped):
        return _check_length(bytes.fromhex(stripped.decode("ascii")), source)
    return _check_length(content, source)


def load_key_file(path: str | os.PathLike[str]) -> bytes | MemberKeys:
    """Returns the team key stored in the file `path` (hex or raw bytes, at least MIN_KEY_BYTES bytes), or the
    `MemberKeys` of a member key file."""
    from formation_mpc.inputs import read_user_bytes

    try:
        content = read_user_bytes(path, "team key file", max_bytes=4096)
    except UsageError as exc:  # missing, a FIFO or device (which would block or never end), too big
        raise TeamKeyError(f"cannot read {exc}") from None
    if content.lstrip().startswith(b"{"):
        return _member_file(content, str(path))[0]
    return _parse_file(content, f"key file {str(path)!r}")


def key_from_env(environ: Mapping[str, str] | None = None) -> bytes | None:
    """Returns the team key held in hex by the FMPC_TEAM_KEY environment variable, or None if it is unset/empty."""
    env = os.environ if environ is None else environ
    value = env.get(ENV_VAR, "").strip()
    if not value:
        return None
    try:
        key = bytes.fromhex(value)
    except ValueError:
        raise TeamKeyError(f"{ENV_VAR} must be the team key in hex digits (e.g. 64 of them), it is not hex") from None
    return _check_length(key, f"environment variable {ENV_VAR}")


def load_team_key(
    path: str | os.PathLike[str] | None = None, environ: Mapping[str, str] | None = None
) -> bytes | MemberKeys:
    """Returns the key from the key file `path` if given (a team key, or a member's keys), else the team key in
    FMPC_TEAM_KEY; TeamKeyError if neither."""
    if path is not None:
        return load_key_file(path)
    key = key_from_env(environ)
    if key is None:
        raise TeamKeyError(f"no team key: pass a key file (e.g. --key-file PATH) or set {ENV_VAR} to the key in hex")
    return key


def generate_key(path: str | os.PathLike[str], *, overwrite: bool = False) -> bytes:
    """Returns a fresh 32-byte team key after writing it in hex to `path`, readable by the owner only (mode 0600).

    Refuses (TeamKeyError) to replace an existing file unless `overwrite`.
    """
    key = secrets.token_bytes(GENERATED_KEY_BYTES)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise TeamKeyError(f"key file {str(path)!r} exists: remove it or pass overwrite=True") from None
    except OSError as exc:
        raise TeamKeyError(f"cannot create key file {str(path)!r}: {exc.strerror or exc}") from None
    with os.fdopen(fd, "wb") as f:
        # The creation mode is filtered by the umask and ignored for an existing file: set it explicitly.
        os.fchmod(f.fileno(), 0o600)
        f.write(key.hex().encode("ascii") + b"\n")
    return key


@dataclass(frozen=True)
class LinkCredentials:
    """A member's Zenoh link credentials: its user name and password, the file of every member's, and (member
    key files) its own member id and every member's Zenoh id, from which a session builds the team's
    access-control rules (`zenoh_transport.access_control`)."""

    user: str
    password: str
    users_file: str
    member: int | None = None
    zids: tuple[tuple[int, str], ...] = ()


def member_user(member: int) -> str:
    """The Zenoh user name of member `member` (its id)."""
    return f"m{member}"


def _link_password(secret: bytes, user: str) -> str:
    return hmac.digest(secret, b"fmpc-link:" + user.encode(), "sha256")[:16].hex()


def member_zid(secret: bytes, member: int) -> str:
    """The Zenoh id of member `member` in the team of `secret`: 32 hex digits, the first one not 0 (Zenoh refuses
    leading zeros). Fixed per run so that the access-control rules can name the session a member dialled."""
    digest = hmac.digest(secret, b"fmpc-zid:" + str(int(member)).encode(), "sha256")[:16]
    return f"{digest[0] | 0x80:02x}" + digest[1:].hex()


def _write_private(path: Path, text: str) -> None:
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        os.fchmod(f.fileno(), 0o600)
        f.write(text)


def write_member_files(folder: str | os.PathLike[str], secret: bytes, members: list[int]) -> dict[int, Path]:
    """Writes one member key file per member (``member-<id>.json``) and the link users file (``link-users.txt``)
    into `folder` (created, mode 0700), all mode 0600; returns member id → key file. The secret is not written."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    users = out / "link-users.txt"
    _write_private(users, "".join(f"{member_user(m)}:{_link_password(secret, member_user(m))}\n" for m in members))
    zids = {str(m): member_zid(secret, m) for m in members}
    files = {}
    for m in members:
        keys = MemberKeys.derive(secret, m, members)
        doc = {
            "format": MEMBER_FORMAT,
            "me": m,
            "members": list(keys.members),
            "pairs": {str(j): k.hex() for j, k in keys.pairs.items()},
            "link": {"user": member_user(m), "password": _link_password(secret, member_user(m)),
                     "users_file": str(users.resolve()), "zids": zids},
        }  # fmt: skip
        files[m] = out / f"member-{m}.json"
        _write_private(files[m], json.dumps(doc) + "\n")
    return files


def _check_zid(zid: object) -> str:
    if not isinstance(zid, str) or not 0 < len(zid) <= 32 or zid[0] == "0" or set(zid) - set("0123456789abcdef"):
        raise ValueError(f"a Zenoh id must be 1-32 lower-case hex digits, not starting with 0, got {str(zid)[:40]!r}")
    return zid


def _member_file(content: bytes, source: str) -> tuple[MemberKeys, LinkCredentials | None]:
    try:
        doc = json.loads(content)
        if not isinstance(doc, dict) or doc.get("format") != MEMBER_FORMAT:
            raise ValueError(f"not a member key file (format {MEMBER_FORMAT})")
        keys = MemberKeys(int(doc["me"]), tuple(int(m) for m in doc["members"]),
                          {int(j): bytes.fromhex(k) for j, k in doc["pairs"].items()})  # fmt: skip
        link = doc.get("link")
        creds = None
        if link is not None:
            zids = tuple(sorted((int(j), _check_zid(z)) for j, z in dict(link.get("zids", {})).items()))
            creds = LinkCredentials(str(link["user"]), str(link["password"]), str(link["users_file"]), keys.me, zids)
    except (ValueError, KeyError, TypeError, RecursionError) as exc:
        raise TeamKeyError(f"member key file {source!r} is malformed: {str(exc)[:120]}") from None
    return keys, creds


def load_member_file(path: str | os.PathLike[str]) -> tuple[MemberKeys, LinkCredentials | None]:
    """The keys and link credentials of a member key file; TeamKeyError naming the file if unusable."""
    from formation_mpc.inputs import read_user_bytes

    try:
        content = read_user_bytes(path, "member key file", max_bytes=1 << 20)
    except UsageError as exc:
        raise TeamKeyError(f"cannot read {exc}") from None
    return _member_file(content, str(path))


def link_credentials(path: str | os.PathLike[str] | None) -> LinkCredentials | None:
    """The link credentials in the key file `path` if it is a member key file, else None."""
    if path is None:
        return None
    from formation_mpc.inputs import read_user_bytes

    try:
        content = read_user_bytes(path, "key file", max_bytes=1 << 20)
    except UsageError:
        return None
    if not content.lstrip().startswith(b"{"):
        return None
    return _member_file(content, str(path))[1]
