"""``tf.train.Example`` decoding (``assets.readers.tf_example``): wire formats, the proto classes, real records."""

from __future__ import annotations

import numpy as np
import pytest
from reader_encoders import encode_example

from assets.readers.tf_example import Example, ExampleError, parse_example
from assets.readers.tfrecord import iter_tfrecord


def _varint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        out.append((v & 0x7F) | (0x80 if v > 0x7F else 0))
        v >>= 7
        if not v:
            return bytes(out)


def _ld(num: int, data: bytes) -> bytes:
    """A length-delimited protobuf field."""
    return _varint((num << 3) | 2) + _varint(len(data)) + data


def test_example_decoder_reads_packed_and_unpacked_lists():
    # Hand-typed wire bytes: Example{features{feature{key: "a", value{float_list{value: [1.5]}}}}}
    golden = bytes.fromhex("0a0f0a0d0a0161120812060a040000c03f")
    assert parse_example(golden) == {"a": pytest.approx(np.array([1.5], np.float32))}
    assert encode_example({"a": np.array([1.5], np.float32)}) == golden
    payload = encode_example(
        {
            "b": [b"ab", b""],
            "f": np.array([1.5, -2.0], np.float32),
            "i": np.array([-1, 7, 2**40]),
            "e": np.zeros(0, np.float32),
        }
    )
    ex = parse_example(payload)
    assert list(ex) == ["b", "e", "f", "i"]  # by key
    assert ex["b"] == [b"ab", b""]
    assert ex["f"].dtype == np.float32 and ex["i"].dtype == np.int64 and ex["e"].dtype == np.float32
    np.testing.assert_array_equal(ex["f"], [1.5, -2.0])
    np.testing.assert_array_equal(ex["i"], [-1, 7, 2**40])
    assert ex["e"].size == 0
    # Unpacked encodings: each float a fixed32 field (wire type 5), each int64 a varint field.
    floats = b"".join(b"\x0d" + np.float32(v).tobytes() for v in (0.5, 3.0))
    ints = b"".join(b"\x08" + _varint(v) for v in (-5, 9))
    entries = (
        _ld(1, _ld(1, b"uf") + _ld(2, _ld(2, floats)))
        + _ld(1, _ld(1, b"ui") + _ld(2, _ld(3, ints)))
        + _ld(1, _ld(1, b"none") + _ld(2, b""))
    )
    ex = parse_example(_ld(1, entries))
    np.testing.assert_array_equal(ex["uf"], [0.5, 3.0])
    np.testing.assert_array_equal(ex["ui"], [-5, 9])
    assert ex["none"].dtype == np.float32 and ex["none"].size == 0  # a Feature with no kind set
    with pytest.raises(ExampleError, match=r"^shard.tfrecord: not a tf.train.Example") as err:
        parse_example(payload[:-3], "shard.tfrecord")
    assert err.value.reason == "bad_protobuf"


def test_example_classes_match_tensorflows_protos():
    d = Example.DESCRIPTOR
    assert d.full_name == "tensorflow.Example" and d.file.name == "tensorflow/core/example/example.proto"
    features = d.fields_by_name["features"].message_type
    assert features.full_name == "tensorflow.Features"
    entry = features.fields_by_name["feature"].message_type
    assert entry.GetOptions().map_entry and entry.fields_by_name["key"].type == entry.fields_by_name["key"].TYPE_STRING
    feature = entry.fields_by_name["value"].message_type
    assert feature.file.name == "tensorflow/core/example/feature.proto"
    assert [f.name for f in feature.oneofs_by_name["kind"].fields] == ["bytes_list", "float_list", "int64_list"]
    assert [f.number for f in feature.fields] == [1, 2, 3]
    for name, typ, packed in (
        ("bytes_list", "TYPE_BYTES", False),
        ("float_list", "TYPE_FLOAT", True),
        ("int64_list", "TYPE_INT64", True),
    ):
        value = feature.fields_by_name[name].message_type.fields_by_name["value"]
        assert value.number == 1 and value.type == getattr(value, typ) and value.GetOptions().packed is packed


@pytest.mark.shared
def test_bridge_records_parse_and_reencode_to_the_same_features(shared_data):
    path = shared_data("bridge_widowx_rlds", "bridge_dataset-train.tfrecord-00000-of-00001")
    for _, payload in list(iter_tfrecord(path))[:5]:
        ex = parse_example(payload, path)
        again = parse_example(encode_example(ex))
        assert list(again) == list(ex)
        for k, v in ex.items():
            if isinstance(v, list):
                assert again[k] == v
            else:
                assert again[k].dtype == v.dtype
                np.testing.assert_array_equal(again[k], v)
