// An independent reading of an MCAP file with the TypeScript reader (@mcap/core), for the Python tests.
//
//   node tests/js/mcap_summary.mjs FILE      prints one JSON object on stdout
//
// It reads the file twice: through the index (McapIndexedReader, chunk CRCs checked) and front to back
// (McapStreamReader, every record). Per topic: the message count from each pass, the schema name and
// encoding, and the first and last "seq" of the JSON payloads (in log-time order); plus the metadata
// record names and the chunk count. Exit status 1 with a one-line error when the file cannot be read.
import { open, readFile } from "node:fs/promises";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { decompress } from "fzstd";

const decompressHandlers = { zstd: (buffer) => decompress(buffer) };

async function indexed(path) {
  const handle = await open(path, "r");
  try {
    const size = BigInt((await handle.stat()).size);
    const readable = {
      size: async () => size,
      read: async (offset, length) => {
        const buffer = new Uint8Array(Number(length));
        await handle.read(buffer, 0, Number(length), Number(offset));
        return buffer;
      },
    };
    const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
    const topics = {};
    const decoder = new TextDecoder();
    for await (const message of reader.readMessages({ validateCrcs: true })) {
      const channel = reader.channelsById.get(message.channelId);
      const schema = reader.schemasById.get(channel.schemaId);
      const entry = (topics[channel.topic] ??= {
        count: 0, schema: schema ? schema.name : "", schema_encoding: schema ? schema.encoding : "",
        message_encoding: channel.messageEncoding, first_seq: null, last_seq: null,
      });
      entry.count += 1;
      const seq = JSON.parse(decoder.decode(message.data)).seq;
      if (seq !== undefined) {
        if (entry.first_seq === null) entry.first_seq = seq;
        entry.last_seq = seq;
      }
    }
    const metadata = [];
    for await (const record of reader.readMetadata()) metadata.push(record.name);
    return { topics, metadata, chunks: reader.chunkIndexes.length,
             statistics_messages: reader.statistics ? Number(reader.statistics.messageCount) : null };
  } finally {
    await handle.close();
  }
}

async function streamed(path) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(new Uint8Array(await readFile(path)));
  const channels = new Map();
  const counts = {};
  let footer = false;
  for (let record; (record = reader.nextRecord()); ) {
    if (record.type === "Channel") channels.set(record.id, record.topic);
    else if (record.type === "Message") {
      const topic = channels.get(record.channelId);
      counts[topic] = (counts[topic] ?? 0) + 1;
    } else if (record.type === "Footer") footer = true;
  }
  return { counts, footer, done: reader.done() };
}

const path = process.argv[2];
if (!path) {
  console.error("usage: node mcap_summary.mjs FILE");
  process.exit(2);
}
try {
  const result = await indexed(path);
  const stream = await streamed(path);
  console.log(JSON.stringify({ reader: "@mcap/core", ...result, stream }));
} catch (error) {
  console.error(`mcap_summary: ${path}: ${error.message}`);
  process.exit(1);
}
