"""Per-activation session keys: X25519 key agreement, HKDF-SHA256, keyed BLAKE2b tags.

Why: on a Zenoh endpoint every session can read and publish every key unless access
control says otherwise (a peer-mode driver routes between the clients connected to it),
so nothing that lets a sender command the robot may travel in the clear. At activation
the client sends an ephemeral X25519 public key ``A``, the driver answers with its own
ephemeral ``B``, and both derive two keys, one per direction::

    k_c2d ‖ k_d2c = HKDF-SHA256(X25519(a, B) = X25519(b, A), salt = none,
                                info = "kinlearn driver v2" ‖ A ‖ B, length 64)

Commands and the deactivation carry ``MAC(k_c2d, message)``, states ``MAC(k_d2c, message)``,
where MAC is keyed BLAKE2b with a 16-byte digest over the header and the values. The
session is named in the clear by ``tag(A)``, the first 8 bytes of BLAKE2b(A) as a
little-endian integer (never 0): knowing it gives no power. A replay fails the strictly
increasing ``seq`` under the MAC, and each activation has fresh keys, so nothing recorded
from an earlier session verifies.

Not stopped by this alone: a process that activates a free driver first, or one that
answers the activation in the driver's place (an active man in the middle at activation;
the client refuses when two answers arrive, and Zenoh access control prevents it).
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

PUBLIC_KEY_SIZE = 32
MAC_SIZE = 16
_INFO = b"kinlearn driver v2"


def tag_of(public_key: bytes) -> int:
    """The public name of the session opened with ``public_key`` (64 bits, never 0)."""
    digest = hashlib.blake2b(public_key, digest_size=8, person=b"kinlearn-tag").digest()
    return int.from_bytes(digest, "little") or 1


def mac(key: bytes, data) -> bytes:
    """Keyed BLAKE2b-128 of ``data`` (bytes-like)."""
    return hashlib.blake2b(data, key=key, digest_size=MAC_SIZE).digest()


def mac_ok(key: bytes, data, tag: bytes) -> bool:
    return hmac.compare_digest(mac(key, data), tag)


@dataclass(frozen=True, slots=True)
class SessionKeys:
    """One activation's keys, as both ends derive them."""

    tag: int  # tag_of(client public key)
    client_to_driver: bytes
    driver_to_client: bytes


class KeyPair:
    """An ephemeral X25519 key pair (one per activation, never stored)."""

    def __init__(self) -> None:
        self._private = X25519PrivateKey.generate()
        self.public = self._private.public_key().public_bytes_raw()

    def session(self, peer_public: bytes, *, client_side: bool) -> SessionKeys:
        """The keys shared with the holder of ``peer_public``; ``ValueError`` if it is unusable.

        ``cryptography`` refuses a peer key that yields the all-zero shared secret (a
        small-order point), so a malformed key cannot force a known session key.
        """
        if len(peer_public) != PUBLIC_KEY_SIZE:
            raise ValueError(f"a public key has {PUBLIC_KEY_SIZE} bytes, not {len(peer_public)}")
        shared = self._private.exchange(X25519PublicKey.from_public_bytes(peer_public))
        client, driver = (self.public, peer_public) if client_side else (peer_public, self.public)
        okm = HKDF(algorithm=hashes.SHA256(), length=64, salt=None, info=_INFO + client + driver)
        material = okm.derive(shared)
        return SessionKeys(tag_of(client), material[:32], material[32:])
