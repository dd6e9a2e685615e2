// An independent MCAP reader for the tests: the TypeScript reference implementation
// (@mcap/core) with a pure-JS zstd. Prints what it read as one JSON object.
// usage: MCAP_JS_DIR=<dir with node_modules> node read_mcap.mjs FILE [--stream]
import { readFile } from "node:fs/promises";
import { createRequire } from "node:module";

const require = createRequire(`${process.env.MCAP_JS_DIR}/`);
const { McapIndexedReader, McapStreamReader } = require("@mcap/core");
const fzstd = require("fzstd");

const [path, mode] = process.argv.slice(2);
const bytes = new Uint8Array(await readFile(path));
const decompressHandlers = { zstd: (buffer) => fzstd.decompress(buffer) };
const text = new TextDecoder();
const out = { counts: {}, schemas: {}, metadata: {}, first: {} };

function take(topic, schema, message) {
  out.counts[topic] = (out.counts[topic] ?? 0) + 1;
  if (!(topic in out.first)) {
    out.schemas[topic] = { name: schema.name, encoding: schema.encoding, data: text.decode(schema.data) };
    out.first[topic] = JSON.parse(text.decode(message.data));
    out.first[topic].__log_time = message.logTime.toString();
    out.first[topic].__publish_time = message.publishTime.toString();
  }
}

if (mode === "--stream") {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(bytes);
  const schemas = new Map();
  const channels = new Map();
  for (let record; (record = reader.nextRecord()); ) {
    if (record.type === "Header") out.library = record.library;
    else if (record.type === "Schema") schemas.set(record.id, record);
    else if (record.type === "Channel") channels.set(record.id, record);
    else if (record.type === "Metadata") out.metadata[record.name] = Object.fromEntries(record.metadata);
    else if (record.type === "Message") {
      const channel = channels.get(record.channelId);
      take(channel.topic, schemas.get(channel.schemaId), record);
    }
  }
  out.done = reader.done();
} else {
  const readable = {
    size: async () => BigInt(bytes.length),
    read: async (offset, size) => bytes.subarray(Number(offset), Number(offset + size)),
  };
  const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  out.library = reader.header.library;
  out.statistics_count = reader.statistics ? Number(reader.statistics.messageCount) : null;
  for await (const record of reader.readMetadata()) {
    out.metadata[record.name] = Object.fromEntries(record.metadata);
  }
  for await (const message of reader.readMessages({ validateCrcs: true })) {
    const channel = reader.channelsById.get(message.channelId);
    take(channel.topic, reader.schemasById.get(channel.schemaId), message);
  }
}
console.log(JSON.stringify(out));
