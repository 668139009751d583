// Read an MCAP log with the TypeScript reader Foxglove uses (@mcap/core's indexed reader),
// decompressing zstd chunks with fzstd; print one JSON line: messages per topic, schemas,
// chunk indexes, attachments, metadata. Used by .ci/run to check rpmctl's logs with a reader
// rpmctl did not write:  node tests/readers/read_mcap.mjs LOG.mcap
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { decompress } from "fzstd";

const path = process.argv[2];
const fh = await open(path, "r");
const size = BigInt((await fh.stat()).size);
const readable = {
  size: async () => size,
  read: async (offset, length) => {
    const buf = new Uint8Array(Number(length));
    await fh.read(buf, 0, Number(length), Number(offset));
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { zstd: (data, size) => decompress(data, new Uint8Array(Number(size))) },
});
const topics = {};
const schemas = {};
for (const [, ch] of reader.channelsById) {
  schemas[ch.topic] = reader.schemasById.get(ch.schemaId)?.name ?? null;
}
let n = 0;
for await (const msg of reader.readMessages()) {
  const topic = reader.channelsById.get(msg.channelId).topic;
  topics[topic] = (topics[topic] ?? 0) + 1;
  JSON.parse(new TextDecoder().decode(msg.data)); // every payload is JSON
  n += 1;
}
let attachments = 0;
for (const _ of reader.attachmentIndexes) attachments += 1;
console.log(JSON.stringify({ messages: n, topics, schemas, chunk_indexes: reader.chunkIndexes.length,
                             attachments, metadata: reader.metadataIndexes.length }));
await fh.close();
