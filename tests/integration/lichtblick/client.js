// A Lichtblick-protocol client: Foxglove's own client library @foxglove/ws-protocol (npm, the one
// Lichtblick and Foxglove Studio 1.x build on), over the `ws` package, subprotocol
// foxglove.websocket.v1. Connects to argv[2], lists the channels, subscribes to every topic
// named in argv[3] (comma-separated) and prints one JSON line once each has delivered argv[4]
// messages: {protocol, server, topics, received: {topic: [{schemaName, timestamp, data}]}}.
"use strict";
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [url, wantArg, countArg] = process.argv.slice(2);
const want = new Set(wantArg.split(","));
const need = Number(countArg || "3");
const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const channels = new Map();
const subs = new Map();
const received = {};
let server = null;

client.on("serverInfo", (info) => { server = info.name; });
client.on("advertise", (chs) => {
  for (const ch of chs) {
    channels.set(ch.id, ch);
    if (want.has(ch.topic) && ![...subs.values()].some((c) => c.id === ch.id)) {
      subs.set(client.subscribe(ch.id), ch);
    }
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const ch = subs.get(subscriptionId);
  if (!ch) return;
  const text = new TextDecoder().decode(data);
  const list = received[ch.topic] || (received[ch.topic] = []);
  if (list.length < need) {
    list.push({ schemaName: ch.schemaName, encoding: ch.encoding, schema: ch.schema,
                timestamp: timestamp.toString(), data: JSON.parse(text) });
  }
  if ([...want].every((t) => (received[t] || []).length >= need)) {
    console.log(JSON.stringify({ protocol: ws.protocol, server,
                                 topics: [...channels.values()].map((c) => c.topic), received }));
    client.close();
    process.exit(0);
  }
});
client.on("error", (e) => { console.error(`client error: ${e && e.message}`); process.exit(1); });
client.on("close", () => { console.error("closed before every topic delivered"); process.exit(1); });
setTimeout(() => { console.error(`timed out; received ${JSON.stringify(Object.keys(received))}`);
  process.exit(2); }, Number(process.env.CLIENT_TIMEOUT_MS || 60000));
