"""Team keys for message authentication: loading from a key file or the environment, and generating one.

A key file holds either the key in hex (what `generate_key` writes: 64 hex digits and a newline) or the
raw key bytes. Contents that are entirely hex digits (surrounding whitespace ignored, even count) are read
as hex; anything else as raw bytes. A random 32-byte raw key is all hex digits with probability
(22/256)³² ≈ 10⁻³⁴, so the rule is unambiguous in practice.
"""

from __future__ import annotations

import os
import secrets
import string
from collections.abc import Mapping

from formation_mpc.errors import UsageError
from formation_mpc.runtime.messages import MIN_KEY_BYTES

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


def load_key_file(path: str | os.PathLike[str]) -> bytes:
    """Returns the team key stored in the file `path` (hex or raw bytes, at least MIN_KEY_BYTES bytes)."""
    from formation_mpc.inputs import read_user_bytes

    try:
        content = read_user_bytes(path, "team key file", max_bytes=4096)
    except UsageError as exc:  # missing, a FIFO or device (which would block or never end), too big
        raise TeamKeyError(f"cannot read {exc}") from None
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


def load_team_key(path: str | os.PathLike[str] | None = None, environ: Mapping[str, str] | None = None) -> bytes:
    """Returns the team key from the key file `path` if given, else from FMPC_TEAM_KEY; TeamKeyError if neither."""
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
