// The npm reference client of the Foxglove WebSocket protocol (@foxglove/ws-protocol, subprotocol
// foxglove.websocket.v1) against the tva Foxglove bridge: connects, prints the server info, the
// advertised channels, then subscribes to TOPIC and prints COUNT messages (payload as hex), one
// JSON object per line, and exits. Usage: node foxglove_client.js ws://HOST:PORT TOPIC COUNT
'use strict';
const { FoxgloveClient } = require('@foxglove/ws-protocol');
const WebSocket = require('ws');

const [url, topic, countText] = process.argv.slice(2);
const count = Number(countText || '1');
const out = (obj) => process.stdout.write(JSON.stringify(obj) + '\n');
const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
ws.on('upgrade', (res) => out({ event: 'upgrade', status: res.statusCode, protocol: res.headers['sec-websocket-protocol'] }));
ws.on('unexpected-response', (req, res) => { out({ event: 'refused', status: res.statusCode }); process.exit(3); });
const client = new FoxgloveClient({ ws });
let subscribed = false;
let received = 0;
client.on('serverInfo', (info) => out({ event: 'serverInfo', name: info.name, capabilities: info.capabilities }));
client.on('advertise', (channels) => {
  out({ event: 'advertise', channels: channels.map((c) => ({ id: c.id, topic: c.topic, encoding: c.encoding,
                                                            schemaName: c.schemaName, schemaEncoding: c.schemaEncoding })) });
  const ch = channels.find((c) => c.topic === topic);
  if (ch && !subscribed) {
    subscribed = true;
    client.subscribe(ch.id);
    out({ event: 'subscribed', topic, channelId: ch.id });
  }
});
client.on('message', (m) => {
  const bytes = Buffer.from(m.data.buffer, m.data.byteOffset, m.data.byteLength);
  out({ event: 'message', subscriptionId: m.subscriptionId, timestamp: m.timestamp.toString(), hex: bytes.toString('hex') });
  received += 1;
  if (received >= count) { client.close(); setTimeout(() => process.exit(0), 50); }
});
client.on('error', (err) => out({ event: 'error', message: String(err && err.message) }));
client.on('close', () => { out({ event: 'close' }); process.exit(received >= count ? 0 : 4); });
setTimeout(() => { out({ event: 'timeout', received }); process.exit(5); }, 30000);
