// Read a recording as Foxglove's own stack does (issue #16: readable by Foxglove): @mcap/core 2.2.2,
// the MCAP library the Foxglove app reads files with (zstd chunks through fzstd), and, for protobuf
// channels, protobufjs built from the file's own FileDescriptorSet, as Foxglove decodes them.
// Prints {topics: {topic: count}, images: {topic: {count, bytes, formats, errors}}, errors, done}:
// every JSON message parsed, every image decoded, its bytes starting as its format says and its
// timestamp equal to its log time; a message that does not decode counts in `errors`.
import fs from "node:fs";
import { McapStreamReader } from "@mcap/core";
import { decompress } from "fzstd";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";

const reader = new McapStreamReader({
  validateCrcs: true,
  decompressHandlers: { zstd: (data, size) => decompress(data, new Uint8Array(Number(size))) },
});
reader.append(fs.readFileSync(process.argv[2]));
const schemas = new Map();
const channels = new Map();
const topics = {};
const images = {};
let errors = 0;
const MAGIC = { jpeg: [0xff, 0xd8, 0xff], png: [0x89, 0x50, 0x4e, 0x47] };
for (let r; (r = reader.nextRecord()); ) {
  if (r.type === "Schema") schemas.set(r.id, r);
  else if (r.type === "Channel") {
    const schema = schemas.get(r.schemaId);
    let decode;
    if (r.messageEncoding === "json" && schema?.encoding === "jsonschema") {
      const text = new TextDecoder();
      decode = (d) => JSON.parse(text.decode(d));
    } else if (r.messageEncoding === "protobuf" && schema?.encoding === "protobuf") {
      const root = protobuf.Root.fromDescriptor(descriptor.FileDescriptorSet.decode(schema.data));
      root.resolveAll();
      const type = root.lookupType(schema.name);
      decode = (d) => type.toObject(type.decode(d), { longs: Number });
    }
    channels.set(r.id, { topic: r.topic, schema: schema?.name, decode });
  } else if (r.type === "Message") {
    const c = channels.get(r.channelId);
    topics[c.topic] = (topics[c.topic] ?? 0) + 1;
    try {
      const m = c.decode(r.data);
      if (c.schema === "foxglove.CompressedImage") {
        const seen = (images[c.topic] ??= { count: 0, bytes: 0, formats: [], errors: 0 });
        seen.count += 1;
        seen.bytes += m.data.length;
        if (!seen.formats.includes(m.format)) seen.formats.push(m.format);
        const stamp = BigInt(m.timestamp.seconds) * 1000000000n + BigInt(m.timestamp.nanos ?? 0);
        const magic = MAGIC[m.format] ?? [-1];
        if (stamp !== r.logTime || !magic.every((b, i) => m.data[i] === b)) seen.errors += 1;
      }
    } catch (e) {
      errors += 1;
    }
  }
}
console.log(JSON.stringify({ topics, images, errors, done: reader.done() }));
