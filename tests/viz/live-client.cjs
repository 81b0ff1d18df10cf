// A Foxglove WebSocket viewer that bellows did not write: the client of the
// npm package @foxglove/ws-protocol (what Foxglove's and Lichtblick's
// data source is built on), with protobufjs to decode every message with
// the schema the server advertised for its channel.
//
// usage: node live-client.cjs ws://HOST:PORT JOINT MIN_PER_CHANNEL SECONDS OUT.json
//
// Subscribes to every channel it is offered, and stops once every channel
// of JOINT has MIN_PER_CHANNEL messages, or after SECONDS. Writes what it
// saw to OUT.json: the subprotocol, the server's info, the channels, a
// count per topic, decode errors, every pose's sequence and values, and the
// first decoded message of each topic. The Rust test judges it.
"use strict";

const fs = require("fs");
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");
const protobuf = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");

const [url, joint, minText, secondsText, out] = process.argv.slice(2);
const min = Number(minText);
const seconds = Number(secondsText);

// BELLOWS_SUBPROTOCOL: offer another name (foxglove.sdk.v1, the SDK's own).
const ws = new WebSocket(url, [process.env.BELLOWS_SUBPROTOCOL || FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const subscriptions = new Map();
const result = {
  subprotocol: null,
  serverInfo: null,
  channels: [],
  counts: {},
  decodeErrors: [],
  poses: [],
  first: {},
  closed: null,
};

// protobufjs names fields in camelCase; read either spelling.
function field(obj, snake) {
  if (obj == null) return undefined;
  if (snake in obj) return obj[snake];
  const camel = snake.replace(/_([a-z])/g, (_, c) => c.toUpperCase());
  return obj[camel];
}

let finished = false;
function finish(why) {
  if (finished) return;
  finished = true;
  result.finished = why;
  fs.writeFileSync(out, JSON.stringify(result));
  try {
    client.close();
  } catch (_) {}
  process.exit(0);
}

client.on("open", () => {
  result.subprotocol = ws.protocol;
});
client.on("serverInfo", (info) => {
  result.serverInfo = { name: info.name, capabilities: info.capabilities };
});
client.on("error", (e) => {
  result.decodeErrors.push(`socket: ${e && e.message}`);
});
client.on("close", (e) => {
  result.closed = e && e.code;
  finish("closed");
});
client.on("advertise", (channels) => {
  for (const ch of channels) {
    result.channels.push({
      topic: ch.topic,
      encoding: ch.encoding,
      schemaName: ch.schemaName,
      schemaEncoding: ch.schemaEncoding,
    });
    let type;
    try {
      const fds = descriptor.FileDescriptorSet.decode(Buffer.from(ch.schema, "base64"));
      type = protobuf.Root.fromDescriptor(fds).lookupType(ch.schemaName);
    } catch (e) {
      result.decodeErrors.push(`${ch.topic}: schema: ${e.message}`);
      continue;
    }
    result.counts[ch.topic] = 0;
    subscriptions.set(client.subscribe(ch.id), { topic: ch.topic, type });
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const sub = subscriptions.get(subscriptionId);
  if (!sub) return;
  let obj;
  try {
    const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
    obj = sub.type.toObject(sub.type.decode(bytes), { longs: String, enums: String });
  } catch (e) {
    result.decodeErrors.push(`${sub.topic}: ${e.message}`);
    return;
  }
  result.counts[sub.topic] += 1;
  if (!(sub.topic in result.first)) result.first[sub.topic] = obj;
  if (sub.topic === `/${joint}/pose`) {
    const b = (x) => ({ u_rad: field(x, "u_rad") ?? 0, v_rad: field(x, "v_rad") ?? 0 });
    result.poses.push({
      sequence: String(field(obj, "sequence")),
      log_time_ns: timestamp.toString(),
      proximal: b(field(obj, "proximal")),
      distal: b(field(obj, "distal")),
      overall: b(field(obj, "overall")),
      lateral_displacement_x_m: field(obj, "lateral_displacement_x_m") ?? 0,
    });
  }
  const mine = Object.keys(result.counts).filter((t) => t.startsWith(`/${joint}/`));
  if (mine.length > 0 && mine.every((t) => result.counts[t] >= min)) finish("enough");
});

setTimeout(() => finish("timeout"), seconds * 1000);
