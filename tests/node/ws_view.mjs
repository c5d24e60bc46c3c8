// A viewer built on Foxglove's own client library, @foxglove/ws-protocol, over `ws`: it
// connects to a running robotd (offering the subprotocol foxglove-sdk servers speak),
// subscribes to every advertised channel, decodes each message with the schema its channel
// advertised (protobuf FileDescriptorSet through protobufjs, or JSON), and after the given
// seconds prints JSON: per topic the count, the schema, the first decoded message's
// timestamp, and the message's log time, with the system clock at receipt; for point
// clouds the most points in one message. `latency`: over every message, the system clock at
// receipt less the message's log time (the robot's reading, on the same machine's clock),
// in milliseconds: count, median, 95th percentile and largest.
import wsProtocol from "@foxglove/ws-protocol";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const [port, seconds] = [process.argv[2], Number(process.argv[3] ?? 5)];
const ws = new WebSocket(`ws://127.0.0.1:${port}`, ["foxglove.sdk.v1"]);
const client = new FoxgloveClient({ ws });
const decoders = new Map();
const topics = {};
const errors = [];
const latenciesMs = [];

function decoderFor(channel) {
  if (channel.encoding === "json") {
    const text = new TextDecoder();
    return (data) => JSON.parse(text.decode(data));
  }
  if (channel.encoding === "protobuf") {
    const bytes = Buffer.from(channel.schema, "base64");
    const set = descriptor.FileDescriptorSet.decode(bytes);
    const root = protobuf.Root.fromDescriptor(set);
    const type = root.lookupType(channel.schemaName);
    return (data) => type.toObject(type.decode(data), { longs: String, defaults: true });
  }
  throw new Error(`unsupported encoding ${channel.encoding} on ${channel.topic}`);
}

client.on("advertise", (channels) => {
  for (const channel of channels) {
    try {
      decoders.set(client.subscribe(channel.id), { channel, decode: decoderFor(channel) });
    } catch (error) {
      errors.push(`${channel.topic}: ${error.message}`);
    }
    topics[channel.topic] ??= { count: 0, schema: channel.schemaName, encoding: channel.encoding };
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const entry = decoders.get(subscriptionId);
  if (!entry) return;
  const topic = topics[entry.channel.topic];
  try {
    const message = entry.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
    topic.count += 1;
    latenciesMs.push(Date.now() - Number(timestamp / 1000000n));
    if (message.point_stride) {
      const points = Buffer.from(message.data, "base64").length / message.point_stride;
      topic.maxPoints = Math.max(topic.maxPoints ?? 0, points);
    }
    if (topic.count === 1) {
      topic.logTimeNs = String(timestamp);
      topic.receivedNs = String(BigInt(Date.now()) * 1000000n);
      const stamp = message.timestamp;
      if (stamp) {
        // google.protobuf.Timestamp in the protobuf schemas, {sec, nsec} in JSON ones.
        const sec = BigInt(stamp.seconds ?? stamp.sec ?? 0);
        topic.timestampNs = String(sec * 1000000000n + BigInt(stamp.nanos ?? stamp.nsec ?? 0));
      }
      topic.fields = Object.keys(message).sort();
    }
  } catch (error) {
    errors.push(`${entry.channel.topic}: ${error.message}`);
  }
});
client.on("error", (error) => errors.push(`client: ${error.message ?? error}`));
function latency() {
  const sorted = [...latenciesMs].sort((a, b) => a - b);
  const at = (q) => sorted[Math.min(sorted.length - 1, Math.floor(q * sorted.length))] ?? null;
  return { count: sorted.length, p50Ms: at(0.5), p95Ms: at(0.95), maxMs: sorted.at(-1) ?? null };
}

setTimeout(() => {
  console.log(JSON.stringify({ topics, errors, latency: latency() }));
  client.close();
  process.exit(0);
}, seconds * 1000);
