"""Frame authentication: Ed25519 signatures from the ``cryptography`` package.

Ed25519 rather than HMAC-SHA256 with a pre-shared key: a vehicle holds only public keys, so a
compromised vehicle cannot forge roadside frames, and one roadside key serves every vehicle.
A signature is 64 bytes and costs tens of microseconds to make or check.

Every message an infra-node publishes carries, as its zenoh attachment, the signer's key id
(the first 8 bytes of SHA-256 of its raw public key) followed by the Ed25519 signature of the
payload. The sender field inside the payload is signed with it, and the vehicle checks that it
matches the key expression, so a frame cannot be moved to another roadside unit's key.

    python -m protocol keygen --out DIR   ->  DIR/infra.key (private, mode 0600), DIR/infra.pub
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

KEY_ID_BYTES = 8
SIGNATURE_BYTES = 64
ATTACHMENT_BYTES = KEY_ID_BYTES + SIGNATURE_BYTES
# why a vehicle refuses a frame on authentication grounds (counted beside the codec's reasons)
UNSIGNED, UNKNOWN_KEY, BAD_SIGNATURE = "unsigned", "unknown_key", "bad_signature"
WRONG_UNIT = "wrong_unit"   # a trusted key, bound to one unit, signing for another


class AuthError(ValueError):
    def __init__(self, reason: str, detail: str):
        self.reason, self.detail = reason, detail
        super().__init__(f"{detail} [{reason}]")


def key_id(public_key: Ed25519PublicKey) -> bytes:
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).digest()[:KEY_ID_BYTES]


def generate_keypair(out_dir: Path) -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    private, public = out_dir / "infra.key", out_dir / "infra.pub"
    if private.exists() or public.exists():
        raise FileExistsError(f"{out_dir} already holds infra.key or infra.pub; choose another folder")
    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    fd = os.open(private, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
    public.write_bytes(key.public_key().public_bytes(serialization.Encoding.PEM,
                                                     serialization.PublicFormat.SubjectPublicKeyInfo))
    return private, public


def _load(path: Path, loader, kind: type, what: str):
    try:
        key = loader(Path(path).read_bytes())
    except OSError as e:
        raise ValueError(f"{path}: cannot read the {what} ({e.strerror})") from None
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: not a PEM {what} ({e})") from None
    if not isinstance(key, kind):
        raise ValueError(f"{path}: not an Ed25519 {what}")
    return key


class Signer:
    def __init__(self, private_key_path: Path):
        self._key = _load(private_key_path, lambda b: serialization.load_pem_private_key(b, None),
                          Ed25519PrivateKey, "private key")
        self.key_id = key_id(self._key.public_key())

    def attachment(self, payload: bytes) -> bytes:
        return self.key_id + self._key.sign(payload)


class Verifier:
    """Accepts only payloads signed by one of the trusted public keys; a key bound to a unit
    (``units``: path -> rsu id) only for that unit's key expressions, so that one unit's key
    cannot speak for another."""

    def __init__(self, public_key_paths: list[Path], units: dict[Path, str] | None = None):
        units = units or {}
        self._keys, self._units = {}, {}
        for p in public_key_paths:
            key = _load(p, serialization.load_pem_public_key, Ed25519PublicKey, "public key")
            self._keys[key_id(key)] = key
            if p in units:
                self._units[key_id(key)] = units[p]

    @classmethod
    def from_arguments(cls, values: list[str]) -> "Verifier":
        """From ``--trust`` values: ``PATH`` (any unit) or ``RSU_ID=PATH`` (that unit only)."""
        paths, units = [], {}
        for value in values:
            unit, sep, path = value.partition("=")
            if not sep or "/" in unit or not unit:
                unit, path = None, value
            paths.append(Path(path))
            if unit is not None:
                units[Path(path)] = unit
        return cls(paths, units)

    def verify(self, payload: bytes, attachment: bytes | None, unit: str | None = None) -> None:
        """Raises ``AuthError`` unless ``payload`` carries a trusted signature, by a key that may
        sign for ``unit`` (the sender its key expression names)."""
        if attachment is None or len(attachment) != ATTACHMENT_BYTES:
            raise AuthError(UNSIGNED, f"no {ATTACHMENT_BYTES}-byte signature attached")
        key = self._keys.get(attachment[:KEY_ID_BYTES])
        if key is None:
            raise AuthError(UNKNOWN_KEY, f"signed by key {attachment[:KEY_ID_BYTES].hex()}, which is not trusted")
        bound = self._units.get(attachment[:KEY_ID_BYTES])
        if bound is not None and unit != bound:
            raise AuthError(WRONG_UNIT, f"signed by the key of {bound}, on the key expression of {unit}")
        try:
            key.verify(attachment[KEY_ID_BYTES:], payload)
        except InvalidSignature:
            raise AuthError(BAD_SIGNATURE, "the signature does not match the payload") from None
