// A Foxglove WebSocket client, Foxglove's own (@foxglove/ws-protocol over the `ws` package), for
// tests/test_live_view.py and bench/bench_live.py:
//   node ws_client.mjs ws://HOST:PORT TOPIC[,TOPIC...] SECONDS [STALL_AFTER_S STALL_FOR_S]
// It ends when the server closes the connection, or after SECONDS.
// It subscribes to the topics as soon as the server advertises them and prints, one JSON object a line:
// the server's info ({"serverInfo": ...}), each channel it subscribed to ({"channel": ...}), and every message
// ({"topic", "logTimeNs", "data"}: the payload as UTF-8 text). With STALL_AFTER_S it stops reading from the
// socket after that many seconds, for STALL_FOR_S (the server's queue for it fills), then reads again.
import WebSocket from "ws";
import wsProtocol from "@foxglove/ws-protocol";

const { FoxgloveClient } = wsProtocol;

const [url, topicList, secondsText, stallAfterText, stallForText] = process.argv.slice(2);
const topics = new Set(topicList.split(","));
// Foxglove SDK servers answer "foxglove.sdk.v1" (the same messages), ours "foxglove.websocket.v1": offer both
const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const bySubscription = new Map();
const decoder = new TextDecoder();
const out = (obj) => process.stdout.write(JSON.stringify(obj) + "\n");

client.on("serverInfo", (info) => out({ serverInfo: info }));
client.on("advertise", (channels) => {
  for (const ch of channels) {
    if (topics.has(ch.topic)) {
      bySubscription.set(client.subscribe(ch.id), ch.topic);
      out({ channel: { topic: ch.topic, schemaName: ch.schemaName, encoding: ch.encoding } });
    }
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
  out({ topic: bySubscription.get(subscriptionId), logTimeNs: timestamp.toString(), data: decoder.decode(bytes) });
});
client.on("error", (err) => {
  process.stderr.write(`ws_client: ${err}\n`);
});
client.on("open", () => {
  if (stallAfterText !== undefined) {
    setTimeout(() => {
      ws._socket.pause(); // nothing read: the server's queue for this client fills, the kernel's buffers too
      setTimeout(() => ws._socket.resume(), Number(stallForText) * 1000);
    }, Number(stallAfterText) * 1000);
  }
});
ws.on("close", () => process.exit(0)); // the server stopped: everything it sent has been read
setTimeout(() => {
  client.close();
  process.exit(0);
}, Number(secondsText) * 1000);
