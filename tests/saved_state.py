"""The framing of a saved state as the kernel writes it (src/codec.rs): the tag
``SFS`` and format byte, the postcard payload, a little-endian CRC-32 of both
(crc32fast's CRC-32 is zlib's). For tests that damage a state under a valid checksum."""

import zlib

TAG = b"SFS\x05"  # format 5: the config holds the observation kind (format 4: a third category fit)


def seal(payload: bytes) -> bytes:
    """``payload`` framed with the tag and a valid checksum."""
    body = TAG + payload
    return body + zlib.crc32(body).to_bytes(4, "little")


def payload(blob: bytes) -> bytes:
    """The payload of a sealed state (tag and checksum removed, not checked)."""
    return blob[len(TAG) : -4]
