// hanim-tools viewer, straight from NATS: the page subscribes to a performer's frames on NATS's own
// WebSocket listener (nats.ws, served from the checkout like X_ITE) and turns each MUTUP frame datagram
// into the same message the viewer's WebSocket sends (hanim_tools/viewer/server.py frame_message), so no
// process stands between the origin's hanim-serve and any number of pages (docs/scaling.md).

const MAGIC = [0x4d, 0x55, 0x54, 0x44];  // "MUTD"
const FLAG_CALIBRATED = 1, FLAG_POSE = 2, FLAG_SENSORS = 4;
const STALE = 1, NOT_SEEN = 4, INFERRED = 16, CONTACT = 32;

// A unit quaternion (w, x, y, z) as an X3D SFRotation: a unit axis and an angle in [0, pi], the
// identity 0 0 1 0 (as hanim_tools.quat.to_axis_angle).
function axisAngle(w, x, y, z) {
  if (w < 0) { w = -w; x = -x; y = -y; z = -z; }
  const n = Math.hypot(w, x, y, z) || 1;
  w /= n; x /= n; y /= n; z /= n;
  const s = Math.hypot(x, y, z);
  if (s < 1e-12) return [0, 0, 1, 0];
  return [x / s, y / s, z / s, 2 * Math.atan2(s, Math.min(1, w))];
}

// A frame datagram (version 2 with the body's pose; docs/protocol.md) as the page's frame message, or
// null for anything else (a frame without the pose, a short or foreign datagram).
export function decodeFrame(buf, n) {
  const dv = new DataView(buf.buffer, buf.byteOffset, buf.byteLength);
  if (buf.byteLength < 40 || MAGIC.some((b, i) => buf[i] !== b) || buf[4] !== 2) return null;
  const performer = buf[5], seq = dv.getUint32(6, true), counter = dv.getUint32(10, true);
  const tUs = Number(dv.getBigUint64(14, true)), mask = dv.getUint16(22, true), flags = buf[24];
  if (!(flags & FLAG_POSE) || mask >> n) return null;
  let at = 28;
  const root = [0, 4, 8].map((k) => dv.getFloat32(at + k, true));
  at += 12;
  const size = 17 + (flags & FLAG_SENSORS ? 16 : 0);
  const rot = [], stale = [], inferred = [], contact = [];
  for (let k = 0; k < n; k++) {
    if (!(mask >> k & 1)) { rot.push([0, 0, 1, 0]); stale.push(k); continue; }
    if (at + size > buf.byteLength) return null;
    const s = buf[at];
    const q = [1, 5, 9, 13].map((o) => dv.getFloat32(at + o, true));
    rot.push(axisAngle(...q));
    if (s & INFERRED) inferred.push(k);
    else if (s & (STALE | NOT_SEEN)) stale.push(k);
    if (s & CONTACT) contact.push(k);
    at += size;
  }
  return { type: "frame", seq, counter, t_us: tUs, rot, stale, calibrated: !!(flags & FLAG_CALIBRATED),
    performer, root, inferred, contact };
}

// The origin's layout (a layout event or the reply to a layout request) as the page's hello, for the
// one performer this page follows.
export function helloOf(layout, performer) {
  const me = (layout.performers || []).find((p) => p.name === performer) || { id: 0, name: performer };
  const body = (layout.bodies || {})[performer];
  const rest = body && body.offsets && body.offsets.length ? body.offsets[0] : [0, 0, 0];
  return { type: "hello", frame_joints: layout.names, performers: [me], rest_roots: { [String(me.id)]: rest },
    sensor_calibration: layout.calibrated === false ? "nominal" : "file", replay: layout.replay || "" };
}

// Connect, ask for the layout (else wait for the next layout event), then hand every frame and event to
// ``handle``; ``linked(up)`` says when the NATS link is up or down. Reconnects on its own.
export async function follow(cfg, handle, linked) {
  const nats = await import("/nats/nats.js");
  const text = new TextDecoder();
  const subject = `${cfg.prefix}.${cfg.performer}`;
  const opts = { servers: cfg.url, name: "hanim-view page", maxReconnectAttempts: -1, reconnectTimeWait: 1000 };
  if (cfg.user) { opts.user = cfg.user; opts.pass = cfg.password || ""; }
  if (cfg.token) opts.token = cfg.token;
  let nc;
  for (;;) {
    try { nc = await nats.connect(opts); break; } catch (e) { linked(false, String(e)); }
    await new Promise((r) => setTimeout(r, 2000));
  }
  linked(true, "");
  (async () => { for await (const s of nc.status()) linked(s.type !== "disconnect" && s.type !== "error", s.type); })();
  let names = null;
  const hello = (layout) => { names = layout.names; handle(helloOf(layout, cfg.performer)); };
  const events = nc.subscribe(`${subject}.events`);
  (async () => {
    for await (const m of events) {
      let ev;
      try { ev = JSON.parse(text.decode(m.data)); } catch (e) { continue; }
      if (!ev || typeof ev.type !== "string") continue;
      if (ev.type === "layout") hello(ev);
      else if (ev.type === "reset") handle({ type: "reset_done", kind: ev.kind, by: ev.by, seq: ev.seq,
        time: new Date().toTimeString().slice(0, 8) });
      else if (ev.type === "reset_pending") handle(ev);
    }
  })();
  try {
    const reply = await nc.request(`${subject}.layout`, nats.Empty, { timeout: 2000 });
    hello(JSON.parse(text.decode(reply.data)));
  } catch (e) { /* no answer yet: the origin's next layout event says it */ }
  for await (const m of nc.subscribe(`${subject}.frames`)) {
    if (!names) continue;
    const msg = decodeFrame(m.data, names.length);
    if (msg) handle(msg);
  }
}
