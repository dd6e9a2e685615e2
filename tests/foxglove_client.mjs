// Foxglove's WebSocket protocol client (@foxglove/ws-protocol over the `ws` package): connect to the URL
// given, subscribe to every channel advertised, print channels and messages as JSON once COUNT
// /control messages have come (or after 20 s).
// With a third argument `stall`, it subscribes and then stops reading its socket for good: a
// viewer that has hung.
//   FOXGLOVE_JS_DIR=dir node foxglove_client.mjs ws://127.0.0.1:8765 COUNT [stall]
import { createRequire } from "node:module";

const require = createRequire(`${process.env.FOXGLOVE_JS_DIR}/`);
const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");

const [url, wanted, stall] = [process.argv[2], Number(process.argv[3]), process.argv[4]];
// The SDK's server speaks the protocol as "foxglove.sdk.v1", the same protocol as the
// "foxglove.websocket.v1" this client library was written for under a new name: offer both.
const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const out = {
  server: null,
  subprotocol: null,
  channels: [],
  messages: [],
  status: [],
  done: false,
};
const bySubscription = new Map();
const decoder = new TextDecoder();

let finished = false;
function finish() {
  if (finished) return;
  finished = true;
  out.subprotocol = ws.protocol;
  // exit once stdout has taken it all: a pipe is written asynchronously
  process.stdout.write(`${JSON.stringify(out)}\n`, () => process.exit(0));
}

client.on("serverInfo", (info) => {
  out.server = info.name;
});
client.on("advertise", (channels) => {
  for (const channel of channels) {
    out.channels.push(channel);
    bySubscription.set(client.subscribe(channel.id), channel);
  }
  console.error(`advertised ${out.channels.length}`);
  if (stall === "stall") {
    ws._socket.pause();
    console.error("stalled");
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  if (finished) return;
  const channel = bySubscription.get(subscriptionId);
  const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
  out.messages.push({
    topic: channel.topic,
    log_time: String(timestamp),
    message: JSON.parse(decoder.decode(bytes)),
  });
  if (out.messages.filter((m) => m.topic === "/control").length >= wanted) {
    out.done = true;
    finish();
  }
});
client.on("status", (status) => out.status.push(status));
client.on("error", (error) => console.error(String(error)));
setTimeout(finish, stall === "stall" ? 60000 : 20000);
