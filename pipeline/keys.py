"""Ed25519 signing keys of the export file (``cryptography``; the car imports this module).

``kerb keys init --out-dir DIR`` writes ``DIR/kerb-signing.key`` (PKCS#8 PEM, mode 0600,
created with ``O_EXCL`` so an existing key is never overwritten, and never printed) and
``DIR/kerb-signing.pub`` (SubjectPublicKeyInfo PEM) that the car is provisioned with. The
key id is the first 16 hex digits of the SHA-256 of the raw 32-byte public key; it goes
into every signed header, so a car can be given a new key (rotation) and say which key a
refused file was signed with.
"""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path

from pipeline.safeio import UnsafePathError, open_regular, read_small

KEY_NAME = "kerb-signing.key"
PUB_NAME = "kerb-signing.pub"
#: A PEM Ed25519 key is ~120 bytes; anything much larger is not one.
_KEY_CAP = 16 * 1024


class KeyError_(UnsafePathError):
    """A key file that cannot be used (missing, wrong type, readable by others...)."""


def key_id(public_key) -> str:
    """16 hex digits naming an Ed25519 public key."""
    # cryptography: only signing and verifying need it
    from cryptography.hazmat.primitives import serialization

    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def init_keys(out_dir) -> dict:
    """Make a new signing key pair in ``out_dir``; refuses to overwrite either file.

    Returns
    -------
    dict
        ``private_key`` and ``public_key`` paths and the ``key_id`` (never the key itself).
    """
    # cryptography: only signing and verifying need it
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    d = Path(os.fspath(out_dir))
    if not os.fspath(out_dir):
        raise KeyError_("--out-dir is empty")
    if d.exists() and not d.is_dir():
        raise KeyError_(f"{d}: not a folder")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise KeyError_(f"{d}: cannot create folder: {e.strerror or e}") from None
    priv_path, pub_path = d / KEY_NAME, d / PUB_NAME
    for p in (priv_path, pub_path):
        if os.path.lexists(p):
            raise KeyError_(f"{p}: already exists; refusing to overwrite a key (move it away first)")
    sk = Ed25519PrivateKey.generate()
    pem = sk.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                           serialization.NoEncryption())
    pub = sk.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    for path, data, mode in ((priv_path, pem, 0o600), (pub_path, pub, 0o644)):
        try:
            fd = os.open(path, flags, mode)
        except FileExistsError:
            raise KeyError_(f"{path}: already exists; refusing to overwrite a key") from None
        except OSError as e:
            raise KeyError_(f"{path}: cannot create: {e.strerror or e}") from None
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), mode)  # whatever the umask
            f.write(data)
    return {"private_key": str(priv_path), "public_key": str(pub_path), "key_id": key_id(sk.public_key())}


def load_private_key(path):
    """The Ed25519 signing key in ``path`` (refused when group/others may read it)."""
    # cryptography: only signing and verifying need it
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    f, st = open_regular(path, "signing key")
    f.close()
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyError_(f"{path}: signing key is readable by others (mode {stat.S_IMODE(st.st_mode):04o}); "
                        "chmod 600 it")
    data = read_small(path, _KEY_CAP, "signing key")
    try:
        sk = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as e:
        raise KeyError_(f"{path}: not a PEM private key without password ({str(e).splitlines()[0][:80]})") from None
    if not isinstance(sk, Ed25519PrivateKey):
        raise KeyError_(f"{path}: not an Ed25519 key ({type(sk).__name__})")
    return sk


def load_public_key(path):
    """The Ed25519 public key in ``path`` (PEM SubjectPublicKeyInfo)."""
    # cryptography: only signing and verifying need it
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    data = read_small(path, _KEY_CAP, "public key")
    try:
        pk = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as e:
        raise KeyError_(f"{path}: not a PEM public key ({str(e).splitlines()[0][:80]})") from None
    if not isinstance(pk, Ed25519PublicKey):
        raise KeyError_(f"{path}: not an Ed25519 public key ({type(pk).__name__})")
    return pk
