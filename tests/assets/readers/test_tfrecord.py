"""TFRecord framing (``assets.readers.tfrecord``): the CRC-32C implementation and its masking."""

from __future__ import annotations

from assets.readers.tfrecord import CRC32C_IMPLEMENTATION, crc32c, masked_crc32c


def test_crc32c_is_the_c_implementation_and_matches_the_reference_vectors():
    assert CRC32C_IMPLEMENTATION == "c"
    assert crc32c(b"") == 0
    assert crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value
    # RFC 3720 (iSCSI) appendix B.4
    assert crc32c(bytes(32)) == 0x8A9136AA
    assert crc32c(b"\xff" * 32) == 0x62A8AB43
    assert crc32c(bytes(range(32))) == 0x46DD794E
    assert crc32c(bytes(range(31, -1, -1))) == 0x113FDB5C


def test_tfrecord_masking():
    # rotate right by 15 bits, add 0xA282EAD8 (mod 2**32)
    assert masked_crc32c(b"") == 0xA282EAD8
    c = 0xE3069283
    assert masked_crc32c(b"123456789") == (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF == 0xC78AB0E5
    # An empty record as TensorFlow writes it: 8 zero bytes of length, 29 03 98 07, (no payload), d8 ea 82 a2.
    assert masked_crc32c(bytes(8)) == 0x07980329
