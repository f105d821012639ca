"""Read a recording with the independent `mcap` Python package (PyPI mcap 1.6).

Prints {"topics": {topic: count}, "summary_messages": N, "json_errors": K} as JSON. Every message
of a `json` channel is parsed; every channel must have a jsonschema schema.
"""
import json
import sys

from mcap.reader import make_reader

counts = {}
json_errors = 0
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f)
    summary = reader.get_summary()
    for schema, channel, message in reader.iter_messages():
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        if schema is None or schema.encoding != "jsonschema":
            json_errors += 1
        if channel.message_encoding == "json":
            try:
                json.loads(message.data)
            except ValueError:
                json_errors += 1
print(json.dumps({
    "topics": counts,
    "summary_messages": summary.statistics.message_count if summary and summary.statistics else None,
    "json_errors": json_errors,
}))
