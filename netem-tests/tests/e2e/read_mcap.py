"""Read a recording with the independent `mcap` Python package (PyPI mcap 1.6) and its protobuf
decoder (mcap-protobuf-support 0.6, Google's protobuf runtime).

Prints {"topics": {topic: count}, "summary_messages": N, "json_errors": K, "images": {...}} as
JSON. Every message of a `json` channel is parsed; every `json` channel must have a jsonschema
schema. Every message of a `protobuf` channel is decoded with the FileDescriptorSet the file
holds (nothing of ours is imported), and must be a `foxglove.CompressedImage` whose message type
has the fields of Foxglove's published one (foxglove-schemas-protobuf); its image bytes must
start as its `format` says. Anything else counts as an error.
"""
import json
import sys

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

MAGIC = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG"}
PUBLISHED = sorted(
    (f.name, f.number, f.type) for f in CompressedImage.DESCRIPTOR.fields
)

counts = {}
json_errors = 0
images = {}
decoders = DecoderFactory()
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f)
    summary = reader.get_summary()
    for schema, channel, message in reader.iter_messages():
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        if channel.message_encoding == "json":
            if schema is None or schema.encoding != "jsonschema":
                json_errors += 1
            try:
                json.loads(message.data)
            except ValueError:
                json_errors += 1
        elif channel.message_encoding == "protobuf":
            seen = images.setdefault(
                channel.topic,
                {"count": 0, "bytes": 0, "formats": [], "frame_ids": [], "errors": 0},
            )
            try:
                image = decoders.decoder_for("protobuf", schema)(message.data)
            except Exception as e:  # noqa: BLE001 - any failure to decode is the finding
                seen["errors"] += 1
                seen["error"] = str(e)
                continue
            fields = sorted(
                (f.name, f.number, f.type) for f in image.DESCRIPTOR.fields
            )
            stamp = image.timestamp.seconds * 1_000_000_000 + image.timestamp.nanos
            if (
                schema.name != "foxglove.CompressedImage"
                or image.DESCRIPTOR.full_name != "foxglove.CompressedImage"
                or fields != PUBLISHED
                or not image.data.startswith(MAGIC.get(image.format, b"?"))
                or stamp != message.log_time
            ):
                seen["errors"] += 1
            seen["count"] += 1
            seen["bytes"] += len(image.data)
            for key, value in (("formats", image.format), ("frame_ids", image.frame_id)):
                if value not in seen[key]:
                    seen[key].append(value)
        else:
            json_errors += 1
print(json.dumps({
    "topics": counts,
    "summary_messages": summary.statistics.message_count if summary and summary.statistics else None,
    "json_errors": json_errors,
    "images": images,
}))
