"""The learner's signature on everything it sends (Ed25519, from `cryptography`).

A worker opens a reply or a policy publication only if it verifies with the run's public
key, which the worker has from its credentials (`services.credentials`), never from the
wire: on the loopback default, where any local process may answer a query or publish on
the policy key, a forged policy or job is refused before it is decoded.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from proto.codec import DecodeError, Limits, decode, encode
from proto.messages import Message, Signed

DEFAULT_LIMITS = Limits()


class Signer:
    """Signs the learner's encoded messages with its private key."""

    def __init__(self, key: Ed25519PrivateKey, run_id: str):
        self._key = key
        self.run_id = run_id
        self.public_hex = public_hex(key.public_key())

    @classmethod
    def generate(cls, run_id: str) -> Signer:
        return cls(Ed25519PrivateKey.generate(), run_id)

    @classmethod
    def from_pem(cls, pem: bytes, run_id: str) -> Signer:
        key = serialization.load_pem_private_key(pem, password=None)
        if not isinstance(key, Ed25519PrivateKey):
            raise ValueError("the signing key is not an Ed25519 private key")
        return cls(key, run_id)

    def pem(self) -> bytes:
        return self._key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )

    def sign(self, body: bytes) -> bytes:
        """`body` (an encoded message) -> the encoded `Signed` envelope."""
        envelope = Signed(run_id=self.run_id, body=body, signature=self._key.sign(body))
        return encode(envelope)

    def seal(self, message: Message) -> bytes:
        return self.sign(encode(message))


class Verifier:
    """Opens `Signed` envelopes with the learner's public key."""

    def __init__(self, public: str | bytes):
        raw = bytes.fromhex(public) if isinstance(public, str) else public
        if len(raw) != 32:
            raise ValueError(f"an Ed25519 public key is 32 bytes, got {len(raw)}")
        self._key = Ed25519PublicKey.from_public_bytes(raw)
        self.public_hex = raw.hex()

    @classmethod
    def from_file(cls, path: Path) -> Verifier:
        """A file holding the key in hex (`learner.pub` of a credentials bundle)."""
        try:
            return cls(path.read_text().strip())
        except ValueError as exc:
            raise ValueError(f"{path}: not an Ed25519 public key in hex ({exc})") from None

    def open(
        self,
        data: bytes,
        expect: Iterable[type[Message]],
        run_id: str,
        limits: Limits = DEFAULT_LIMITS,
    ) -> Message:
        """The message inside a verified envelope, or DecodeError (`bad_signature` if the
        signature does not verify with this key)."""
        envelope = decode(data, (Signed,), run_id, limits)
        assert isinstance(envelope, Signed)
        try:
            self._key.verify(envelope.signature, envelope.body)
        except InvalidSignature:
            raise DecodeError("bad_signature", "not signed by this run's learner") from None
        return decode(envelope.body, expect, run_id, limits)


def public_hex(key: Ed25519PublicKey) -> str:
    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw).hex()
