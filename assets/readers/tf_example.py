"""``tf.train.Example`` through the ``protobuf`` runtime, without TensorFlow.

The message classes are built at import time from descriptors written out here, matching
``tensorflow/core/example/feature.proto`` and ``example.proto`` (package ``tensorflow``)::

    message BytesList { repeated bytes value = 1; }
    message FloatList { repeated float value = 1 [packed = true]; }
    message Int64List { repeated int64 value = 1 [packed = true]; }
    message Feature   { oneof kind { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }
    message Features  { map<string, Feature> feature = 1; }
    message Example   { Features features = 1; }

They live in a private descriptor pool, so they never clash with TensorFlow's own if both are
imported in one process. Parsing accepts packed and unpacked lists alike (protobuf does).
``parse_example`` returns the features sorted by key: a protobuf map has no order of its own
(neither on the wire, where the writer's map order shows, nor once parsed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError

PACKAGE = "tensorflow"
FEATURE_PROTO = "tensorflow/core/example/feature.proto"
EXAMPLE_PROTO = "tensorflow/core/example/example.proto"

_F = descriptor_pb2.FieldDescriptorProto


class ExampleError(ValueError):
    """A payload is not a well-formed ``tf.train.Example``; names the file and the problem."""

    reason = "bad_protobuf"

    def __init__(self, source: Path | str, problem: str):
        self.source, self.problem = source, problem
        super().__init__(f"{source}: {problem}")


def _field(
    msg: descriptor_pb2.DescriptorProto,
    name: str,
    number: int,
    typ: int,
    label: int = _F.LABEL_OPTIONAL,
    type_name: str | None = None,
    oneof_index: int | None = None,
    packed: bool = False,
) -> None:
    f = msg.field.add(name=name, number=number, type=typ, label=label)
    if type_name is not None:
        f.type_name = f".{PACKAGE}.{type_name}"
    if oneof_index is not None:
        f.oneof_index = oneof_index
    if packed:
        f.options.packed = True


def _feature_file() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=FEATURE_PROTO, package=PACKAGE, syntax="proto3")
    _field(fdp.message_type.add(name="BytesList"), "value", 1, _F.TYPE_BYTES, _F.LABEL_REPEATED)
    _field(fdp.message_type.add(name="FloatList"), "value", 1, _F.TYPE_FLOAT, _F.LABEL_REPEATED, packed=True)
    _field(fdp.message_type.add(name="Int64List"), "value", 1, _F.TYPE_INT64, _F.LABEL_REPEATED, packed=True)
    feature = fdp.message_type.add(name="Feature")
    feature.oneof_decl.add(name="kind")
    for number, (name, typ) in enumerate(
        (("bytes_list", "BytesList"), ("float_list", "FloatList"), ("int64_list", "Int64List")), 1
    ):
        _field(feature, name, number, _F.TYPE_MESSAGE, type_name=typ, oneof_index=0)
    features = fdp.message_type.add(name="Features")
    entry = features.nested_type.add(name="FeatureEntry")  # what protoc makes of map<string, Feature>
    entry.options.map_entry = True
    _field(entry, "key", 1, _F.TYPE_STRING)
    _field(entry, "value", 2, _F.TYPE_MESSAGE, type_name="Feature")
    _field(features, "feature", 1, _F.TYPE_MESSAGE, _F.LABEL_REPEATED, type_name="Features.FeatureEntry")
    return fdp


def _example_file() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(
        name=EXAMPLE_PROTO, package=PACKAGE, syntax="proto3", dependency=[FEATURE_PROTO]
    )
    _field(fdp.message_type.add(name="Example"), "features", 1, _F.TYPE_MESSAGE, type_name="Features")
    return fdp


def _build_classes() -> dict[str, type]:
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_feature_file())
    pool.Add(_example_file())
    names = ("Example", "Features", "Feature", "BytesList", "FloatList", "Int64List")
    return {n: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.{n}")) for n in names}


_CLASSES = _build_classes()
Example = _CLASSES["Example"]
Features = _CLASSES["Features"]
Feature = _CLASSES["Feature"]
BytesList = _CLASSES["BytesList"]
FloatList = _CLASSES["FloatList"]
Int64List = _CLASSES["Int64List"]

FeatureValue = np.ndarray | list[bytes]


def feature_value(feature) -> FeatureValue:
    """One ``Feature`` as a float32 / int64 array or a list of bytes (no kind set: an empty float32 array)."""
    kind = feature.WhichOneof("kind")
    if kind == "bytes_list":
        return list(feature.bytes_list.value)
    if kind == "float_list":
        return _floats(feature.float_list)
    if kind == "int64_list":
        values = feature.int64_list.value
        return np.fromiter(values, dtype=np.int64, count=len(values))
    return np.zeros(0, np.float32)


def _floats(float_list) -> np.ndarray:
    """The values of a ``FloatList`` as float32.

    Fast path: a ``FloatList`` re-serializes as one packed field (tag, varint length, 4 bytes
    per value), so its last ``4 n`` bytes are the little-endian floats. When the size says
    otherwise (unknown fields kept from the input), the values are copied one by one.
    """
    values = float_list.value
    n = len(values)
    if n == 0:
        return np.zeros(0, np.float32)
    data = float_list.SerializeToString()
    if len(data) == 1 + _varint_size(4 * n) + 4 * n:
        return np.frombuffer(data, dtype="<f4", count=n, offset=len(data) - 4 * n).astype(np.float32)
    return np.fromiter(values, dtype=np.float32, count=n)


def _varint_size(v: int) -> int:
    return max(1, (v.bit_length() + 6) // 7)


def parse_example(payload: bytes, source: Path | str = "<payload>") -> dict[str, FeatureValue]:
    """Decode a serialized ``tf.train.Example`` into {feature key: float32 / int64 array or list of bytes}, by key.

    Raises ``ExampleError`` (reason ``bad_protobuf``) naming ``source`` when the bytes do not parse.
    """
    try:
        ex = Example.FromString(payload)
    except DecodeError as exc:
        raise ExampleError(source, f"not a tf.train.Example ({exc})") from exc
    features = ex.features.feature
    return {key: feature_value(features[key]) for key in sorted(features)}
