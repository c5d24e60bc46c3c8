// Reads an MCAP file the way Foxglove does: @mcap/core's McapIndexedReader on the file's
// summary, chunk and message indexes (no streaming fallback), every message by index.
// Prints JSON: {messages, chunks, topics: {topic: count}, logTimeDecreases, firstLogTimeNs, lastLogTimeNs}.
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";

const handle = await open(process.argv[2], "r");
try {
  const reader = await McapIndexedReader.Initialize({
    readable: new FileHandleReadable(handle),
    decompressHandlers: await loadDecompressHandlers(),
  });
  const topics = {};
  let messages = 0;
  let decreases = 0;
  let previous = -1n;
  let first = null;
  let last = null;
  for await (const message of reader.readMessages()) {
    const topic = reader.channelsById.get(message.channelId).topic;
    topics[topic] = (topics[topic] ?? 0) + 1;
    messages += 1;
    if (message.logTime < previous) decreases += 1;
    previous = message.logTime;
    first ??= message.logTime;
    last = message.logTime;
  }
  console.log(JSON.stringify({
    messages,
    chunks: reader.chunkIndexes.length,
    topics,
    logTimeDecreases: decreases,
    firstLogTimeNs: String(first),
    lastLogTimeNs: String(last),
  }));
} finally {
  await handle.close();
}
