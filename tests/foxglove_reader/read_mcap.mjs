// Prints, as JSON, what Foxglove's MCAP reader (@mcap/core) finds in a file: each channel's topic,
// encodings and schema, the message count per topic from reading every message, the counts the
// file's summary declares, and the metadata names. Every JSON message is parsed, as Foxglove does.
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { decompress } from "fzstd";

const path = process.argv[2];
const handle = await open(path, "r");
const { size } = await handle.stat();
const readable = {
  size: async () => BigInt(size),
  read: async (offset, length) => {
    const buf = new Uint8Array(Number(length));
    await handle.read(buf, 0, Number(length), Number(offset));
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { zstd: (data, decompressedSize) => decompress(data, new Uint8Array(Number(decompressedSize))) },
});
const channels = {};
for (const [id, ch] of reader.channelsById) {
  const schema = reader.schemasById.get(ch.schemaId);
  channels[id] = { topic: ch.topic, messageEncoding: ch.messageEncoding, schemaName: schema ? schema.name : "" };
}
const counts = {};
let jsonErrors = 0;
const decoder = new TextDecoder();
for await (const msg of reader.readMessages()) {
  const topic = channels[msg.channelId].topic;
  counts[topic] = (counts[topic] ?? 0) + 1;
  if (channels[msg.channelId].messageEncoding === "json") {
    try {
      JSON.parse(decoder.decode(msg.data));
    } catch {
      jsonErrors += 1;
    }
  }
}
const declared = {};
for (const [id, n] of reader.statistics?.channelMessageCounts ?? []) {
  declared[channels[id].topic] = Number(n);
}
const metadata = reader.metadataIndexes.map((m) => m.name);
await handle.close();
console.log(JSON.stringify({ channels: Object.values(channels), counts, declared, metadata, jsonErrors }));
