// hanim-tools viewer: loads the humanoid into X_ITE and drives it from the WebSocket.
// Streamed frames set the MotionUpdater Script's set_pose field (the thesis's Figure 19:
// its ROUTEs move the joints); a humanoid without that Script gets each HAnimJoint's
// rotation set directly. window.hanimViewer exposes the state for tests.
"use strict";

const state = window.hanimViewer = {
  ready: false, connected: false, paused: false, frames: 0, applied: 0,
  latencies: [], errors: [], lastFrame: null, config: null,
};
window.addEventListener("error", (e) => state.errors.push(String(e.message || e)));
window.addEventListener("unhandledrejection", (e) => state.errors.push(String(e.reason)));

const $ = (id) => document.getElementById(id);
const nowUs = () => (performance.timeOrigin + performance.now()) * 1000;

function quatToRotation(w, x, y, z) {
  const s = Math.hypot(x, y, z);
  if (s < 1e-12) return [0, 0, 1, 0];
  if (w < 0) { w = -w; x = -x; y = -y; z = -z; }
  return [x / s, y / s, z / s, 2 * Math.atan2(s, w)];
}

const showResets = (on) => { for (const id of ["reset", "reset-yaw", "reset-mounting"]) $(id).hidden = !on; };

function rotationToEuler(x, y, z, a) {  // the inverse of eulerToRotation: degrees about x, then y, then z
  const s = Math.sin(a / 2), n = Math.hypot(x, y, z) || 1;
  const w = Math.cos(a / 2), qx = (x / n) * s, qy = (y / n) * s, qz = (z / n) * s;
  const r00 = 1 - 2 * (qy * qy + qz * qz), r10 = 2 * (qx * qy + w * qz), r20 = 2 * (qx * qz - w * qy);
  const r21 = 2 * (qy * qz + w * qx), r22 = 1 - 2 * (qx * qx + qy * qy);
  const d = 180 / Math.PI;
  return [Math.atan2(r21, r22) * d, Math.asin(Math.max(-1, Math.min(1, -r20))) * d, Math.atan2(r10, r00) * d];
}

function eulerToRotation(ax, ay, az) {  // degrees, applied x then y then z
  const h = Math.PI / 360;
  const [cx, sx, cy, sy, cz, sz] = [Math.cos(ax * h), Math.sin(ax * h), Math.cos(ay * h), Math.sin(ay * h),
                                    Math.cos(az * h), Math.sin(az * h)];
  // q = qz * qy * qx
  const w = cz * cy * cx + sz * sy * sx, x = cz * cy * sx - sz * sy * cx;
  const y = cz * sy * cx + sz * cy * sx, z = sz * cy * cx - cz * sy * sx;
  return quatToRotation(w, x, y, z);
}

async function main() {
  const config = state.config = await (await fetch("/config.json")).json();
  const playback = config.mode === "playback";  // a recording the server plays to the page
  $("title").textContent = `${config.title} — ${config.mode === "view" ? "hanim-view" : playback ? "recording" : "live"}`;
  const browser = X3D.getBrowser($("canvas"));
  tuneForRenderer(browser);
  await browser.loadURL(new X3D.MFString("/model.x3d"));
  const scene = browser.currentScene;
  const named = (name) => { try { return scene.getNamedNode(name); } catch (e) { return null; } };
  const updater = config.script ? named("MotionUpdater") : null;
  const joints = config.joints.map((n) => named("hanim_" + n));
  state.scene = scene;
  state.rotationOf = (name) => {
    const j = named("hanim_" + name);
    if (!j) return null;
    const r = j.rotation;
    return [r.x, r.y, r.z, r.angle];
  };
  state.translationOf = (name) => {
    const j = named("hanim_" + name);
    if (!j) return null;
    const t = j.translation;
    return [t.x, t.y, t.z];
  };
  state.setJoint = (name, x, y, z, a) => {
    const j = named("hanim_" + name);
    if (j) j.rotation = new X3D.SFRotation(x, y, z, a);
  };
  let frameIndex = null;  // the model's joints -> positions in the stream's frames
  const stage = await setupStage(browser, scene, named, config);
  // Several performers: the first drives the page's humanoid, each other one a copy beside it (+X, which is
  // the picture's right from the front), in the order the server lists them.
  const performers = state.performers = { first: null, others: {}, names: [] };
  const showPerformers = async (list) => {
    if (!list || list.length < 2 || performers.names.length) return;
    performers.first = list[0].id;
    performers.names = list.map((p) => p.name);
    const [lo, hi] = config.bounds;
    const spacing = (hi[0] - lo[0]) * 1.8 + 0.3;
    $("performers").textContent = $("performers").title = `performers, left to right: ${performers.names.join(", ")}`;
    $("performers").hidden = false;
    for (const [i, p] of list.entries()) {
      if (i === 0) continue;
      const copy = await browser.createX3DFromURL(new X3D.MFString("/model.x3d"));
      const place = scene.createNode("Transform");
      place.translation = new X3D.SFVec3f(i * spacing, 0, 0);
      place.children = new X3D.MFNode(...copy.rootNodes);
      scene.addRootNode(place);
      const find = (n) => { try { return copy.getNamedNode("hanim_" + n); } catch (e) { return null; } };
      performers.others[p.id] = config.joints.map(find);
    }
    stage.frame((list.length - 1) * spacing);
  };
  state.showPerformers = showPerformers;
  if (config.performers) await showPerformers(config.performers);

  // The root walks: the frame's root place less where the performer's root rests, scaled to this humanoid
  // (its hips' height over the performer's) and into its units; the root joint's translation moves by it.
  const rootJoints = { first: joints[0] };
  const moveRoot = (msg, joint) => {
    const rest = (state.restRoots || config.rest_roots || {})[String(msg.performer || 0)];
    if (!joint || !rest || !msg.root) return null;
    const p = config.placement;
    const ratio = rest[1] > 0.1 && p.hip > 0.01 ? p.hip / rest[1] : 1;
    const world = [0, 1, 2].map((k) => (msg.root[k] - rest[k]) * ratio);
    joint.translation = new X3D.SFVec3f(...[0, 1, 2].map((k) => p.root[k] + world[k] / p.scale));
    return world;
  };
  function apply(msg) {
    if (!frameIndex) {
      const names = msg.joints || state.frameJoints || [];
      frameIndex = config.joints.map((n) => names.indexOf(n));
    }
    const rots = frameIndex.map((k) => (k >= 0 ? msg.rot[k] : [0, 0, 1, 0]));
    const other = performers.others[msg.performer || 0];
    const moved = moveRoot(msg, other ? other[0] : rootJoints.first);
    if (moved && !other) { state.moved = moved; stage.follow(moved); }
    if (other) {  // a second (third...) performer: its own copy of the humanoid, joints set directly
      rots.forEach((r, i) => { if (other[i]) other[i].rotation = new X3D.SFRotation(r[0], r[1], r[2], r[3]); });
    } else if (performers.first !== null && (msg.performer || 0) !== performers.first) {
      return;  // a performer whose copy is still loading
    } else if (updater) {
      updater.set_pose = new X3D.MFRotation(...rots.map((r) => new X3D.SFRotation(r[0], r[1], r[2], r[3])));
    } else {
      rots.forEach((r, i) => { if (joints[i]) joints[i].rotation = new X3D.SFRotation(r[0], r[1], r[2], r[3]); });
    }
    state.applied += 1;
    const lat = (nowUs() - msg.t_us) / 1000;
    state.latencies.push(lat);
    if (state.latencies.length > 5000) state.latencies.splice(0, 1000);
  }

  state.ready = true;
  if (config.mode === "view") {
    $("connection").textContent = "no stream";
    $("connection").className = "badge idle";
    showResets(false);  // nothing to reset here
    $("sensors").hidden = true;
    $("pause").hidden = true;
    const sync = buildJointControls(config.joints, state.setJoint);
    setupTimeline(scene, named, joints[0], stage.follow, sync);
    return;
  }

  if (playback) {
    showResets(false);  // nothing to reset here
    $("sensors").hidden = true;
    $("pause").hidden = true;  // the timeline's play button pauses
  }
  let ws = null, backoff = 250, window_frames = 0, lastRate = performance.now();
  const send = (msg) => { if (ws && ws.readyState === 1) ws.send(JSON.stringify(msg)); };
  const connect = () => {
    if (config.nats) {  // straight from NATS's WebSocket listener: no viewer process between (natsview.js)
      showResets(false);  // a viewer's NATS credentials are read-only
      import("/static/natsview.js").then((nv) => nv.follow(config.nats, handle, (up) => {
        state.connected = up;
        showConnection();
      }));
      return;
    }
    ws = new WebSocket(`ws://${location.host}/ws`);
    ws.onopen = () => { state.connected = true; backoff = 250; showConnection(); };
    ws.onclose = () => {
      state.connected = false;
      showConnection();
      setTimeout(connect, backoff);
      backoff = Math.min(backoff * 2, 2000);  // a local viewer comes back within seconds: try every 2 s at most
    };
    ws.onmessage = (ev) => handle(JSON.parse(ev.data));
  };
  const handle = (msg) => {
      if (msg.type === "hello") {
        state.frameJoints = msg.frame_joints;
        frameIndex = null;
        // The server runs on its converters' nominal scale (no calibration file): say so, always.
        state.sensorCalibration = msg.sensor_calibration || "";
        state.restRoots = msg.rest_roots || {};
        // A replay's server has no sensors: the page says whose recording it plays, and what the recording
        // says of its calibration; resets are the recording's, not the page's to ask for.
        state.replay = msg.replay || "";
        const cal = $("sensorcal");
        cal.hidden = msg.sensor_calibration !== "nominal";
        cal.textContent = state.replay ? "recorded on nominal sensor calibration" : "sensors: nominal calibration";
        cal.title = state.replay ? "the hanim-serve that made this recording had no calibration file"
          : "hanim-serve has no calibration file: orientations may drift or be off (hanim-serve --calibration FILE)";
        showResets(!playback && !state.replay);
        if (state.replay) {
          $("sensors").hidden = true;
          $("title").textContent = `${config.title} — replay`;
        }
        if (msg.sensors && !playback && !state.replay) showSensors(msg.sensors);
        if (msg.performers) showPerformers(msg.performers);
        if (msg.playback) showPlayback(msg.playback);
        return;
      }
      if (msg.type === "sensors") { if (!state.replay) showSensors(msg.rows); return; }
      if (msg.type === "status") { state.upstream = msg; showConnection(); return; }
      if (msg.type === "reset_pending") { showPending(msg); return; }
      if (msg.type === "reset_done") {
        clearInterval(state.countdown);
        state.lastReset = msg;
        $("resetinfo").textContent = `${msg.kind} reset by ${msg.by || "?"} at ${msg.time} (frame ${msg.seq})`;
        return;
      }
      if (msg.type !== "frame") return;
      if (playback && state.timeline) state.timeline.show(msg);
      state.frames += 1;
      window_frames += 1;
      state.lastFrame = msg;
      state.lastFrameAt = performance.now();
      const names = state.frameJoints || [];
      state.allStale = msg.stale.length > 0 && msg.stale.length >= names.length;
      const staleText = msg.stale.length
        ? `stale: ${msg.stale.map((k) => names[k] || `sensor ${k}`).join(", ")}` : "all sensors live";
      if ($("stale").textContent !== staleText) { $("stale").textContent = staleText; $("stale").title = staleText; }
      showConnection();
      $("calibration").textContent = state.replay
        ? (msg.calibrated ? "calibrated when recorded" : "not calibrated when recorded (before its reset)")
        : msg.calibrated ? "calibrated" : "not calibrated (reset pose)";
      const inferred = (msg.inferred || []).map((k) => names[k] || `joint ${k}`);
      state.inferred = inferred;
      $("inferred").hidden = !inferred.length;
      const text = `inferred (no sensor): ${inferred.join(", ")}`;
      if (inferred.length && $("inferred").textContent !== text) {
        $("inferred").textContent = text;
        $("inferred").title = `${text}: their rotations follow the body's rules (docs/body.md)`;
      }
      if (!state.paused) apply(msg);
  };
  // The badge says what is true now: the page's link, the hanim-serve behind it, and whether data arrives.
  const showConnection = () => {
    const badge = $("connection");
    const silent = performance.now() - (state.lastFrameAt || 0) > 1000;
    let text, cls;
    if (!state.connected) { text = "viewer disconnected — retrying"; cls = "off"; }
    else if (playback) {
      const pb = state.playbackState || {};
      text = pb.state === "ready" ? "recording" : pb.state === "error" ? `cannot play: ${pb.reason}` : "loading the recording…";
      cls = pb.state === "error" ? "off" : "on";
    }
    else if (state.upstream && state.upstream.upstream === "down") {
      text = `no data: ${state.upstream.reason || "the hanim-serve is down"}`; cls = "off";
    } else if (state.replay) {
      text = silent ? `replay of ${state.replay}: no frames (it has ended)` : `replay of ${state.replay}`;
      cls = silent ? "idle" : "on";
    } else if (silent) { text = "no data arriving"; cls = "off"; }
    else if (state.allStale) { text = "no data: all sensors are stale"; cls = "off"; }
    else { text = "connected"; cls = "on"; }
    state.status = text;
    if (badge.textContent !== text) badge.textContent = text;
    badge.className = `badge ${cls}`;
    if (silent || !state.connected) { $("latency").textContent = "latency –"; $("rate").textContent = "0 frames/s"; }
  };
  // A recording: the timeline's buttons ask the server, which sends the frames; each frame says where it is.
  const showPlayback = (pb) => {
    state.playbackState = pb;
    showConnection();
    if (pb.state !== "ready" || state.timeline) return;
    const tl = state.timeline = { duration: pb.duration, frames: pb.frames, t: 0, playing: false, speed: 1 };
    tl.show = (msg) => {
      tl.t = msg.time;
      tl.playing = msg.playing;
      $("scrub").value = String(Math.round(1000 * tl.t / (tl.duration || 1)));
      $("time").textContent = `${tl.t.toFixed(2)} / ${tl.duration.toFixed(2)} s`;
      $("play").textContent = tl.playing ? "pause" : "play";
    };
    tl.play = () => send({ type: "play", t: tl.t });
    tl.pause = () => send({ type: "pause", t: tl.t });
    tl.setTime = (t) => send({ type: "seek", t });
    $("timeline").hidden = false;
    $("play").onclick = () => (tl.playing ? tl.pause() : tl.play());
    $("speed").onchange = () => send({ type: "speed", speed: parseFloat($("speed").value) || 1 });
    $("scrub").oninput = () => send({ type: "seek", t: tl.duration * parseInt($("scrub").value, 10) / 1000 });
    $("time").textContent = `0.00 / ${tl.duration.toFixed(2)} s`;
  };
  if (playback && config.playback) showPlayback(config.playback);
  connect();
  setInterval(showConnection, 250);
  // A reset is taken by the hanim-serve after its countdown; the page counts down with it.
  const showPending = (msg) => {
    clearInterval(state.countdown);
    const info = $("resetinfo");
    const who = `${msg.kind} reset by ${msg.by || "?"}`;
    if (msg.state === "counting") {
      const end = performance.now() + msg.delay * 1000;
      const tick = () => {
        const left = Math.max(0, (end - performance.now()) / 1000);
        info.textContent = `${who} in ${left.toFixed(1)} s: ${msg.pose}`;
        if (left <= 0) clearInterval(state.countdown);
      };
      tick();
      state.countdown = setInterval(tick, 100);
    } else if (msg.state === "waiting") {
      info.textContent = `${who}: keep still…`;
    } else {
      info.textContent = `${who} cancelled: ${msg.reason}`;
    }
    state.pending = msg;
  };
  // The server's sensors (or SlimeVR trackers): state, battery, and for a tracker its joint, which
  // one click (choose, assign) changes for every client of the server.
  const choices = {};  // a joint chosen on the panel and not assigned yet survives the panel's refresh
  const showSensors = (rows) => {
    const text = JSON.stringify(rows);
    if (text === state.sensorsText) return;
    state.sensorsText = text;
    state.sensors = rows;
    const box = $("sensor-rows");
    $("sensors").hidden = false;
    box.textContent = "";
    const skeleton = state.frameJoints || config.joints;
    // With several performers (tracker sets) a tracker goes on "performer/joint".
    const joints = performers.names.length > 1
      ? performers.names.flatMap((n) => skeleton.map((j) => `${n}/${j}`)) : skeleton;
    for (const r of rows) {
      const tracker = r.id.includes("/");
      const row = document.createElement("div");
      row.className = `sensor ${r.assigned ? r.state.replace(" ", "-") : "unassigned"}`;
      row.dataset.id = r.id;
      const id = document.createElement("span");
      id.className = "id";
      id.textContent = tracker ? r.id : (r.joint || r.id);
      const st = document.createElement("span");
      st.className = "state";
      st.textContent = (r.assigned ? r.state : "not assigned") + (r.battery != null ? ` · ${Math.round(r.battery * 100)}%` : "");
      row.append(id, st);
      if (r.warning) {  // its MAC moved to another address while live: another device may be posing as it
        const warn = document.createElement("div");
        warn.className = "warning";
        warn.textContent = `⚠ ${r.warning}`;
        row.append(warn);
      }
      if (tracker) {
        const line = document.createElement("div");
        line.className = "assign";
        const pick = document.createElement("select");
        pick.append(new Option("(no joint)", ""));
        const chosen = r.id in choices ? choices[r.id] : r.joint;
        for (const j of joints) pick.append(new Option(j, j, false, j === chosen));
        pick.onchange = () => { choices[r.id] = pick.value; };
        const go = document.createElement("button");
        go.type = "button";
        go.textContent = r.assigned ? "move" : "assign";
        go.onclick = () => {
          delete choices[r.id];
          if (ws && ws.readyState === 1) ws.send(JSON.stringify({ type: "assign", tracker: r.id, joint: pick.value }));
        };
        line.append(pick, go);
        row.append(line);
      }
      box.append(row);
    }
  };
  const askReset = (kind) => { if (ws && ws.readyState === 1) ws.send(JSON.stringify({ type: "reset", kind })); };
  $("reset").onclick = () => askReset("full");
  $("reset-yaw").onclick = () => askReset("yaw");
  $("reset-mounting").onclick = () => askReset("mounting");
  $("pause").onclick = () => {
    state.paused = !state.paused;
    $("pause").textContent = state.paused ? "resume" : "pause";
  };
  setInterval(() => {
    const t = performance.now();
    $("rate").textContent = `${(window_frames * 1000 / (t - lastRate)).toFixed(0)} frames/s`;
    window_frames = 0;
    lastRate = t;
    const l = state.latencies.slice(-200).sort((a, b) => a - b);
    if (l.length && performance.now() - (state.lastFrameAt || 0) <= 1000) $("latency").textContent = `latency ${l[Math.floor(l.length / 2)].toFixed(1)} ms`;
  }, 1000);
}

// The stage around the humanoid: camera presets framed on its box (front, side, top, and a default
// three-quarter view from the front left, where an arm raised forward shows), a floor grid, a
// skeleton overlay (a line from each joint to each child joint, seen through the body, which turns
// see-through: transparent shapes are drawn after opaque ones), and a
// TouchSensor on every segment that names its joint under the pointer.
async function setupStage(browser, scene, named, config) {
  const [lo, hi] = config.bounds;
  const c = [0, 1, 2].map((k) => (lo[k] + hi[k]) / 2);
  const height = Math.max(hi[1] - lo[1], 0.3);
  const fov = 0.7;
  const d = (0.8 * height) / Math.tan(fov / 2);  // room for arms raised above the head
  const a = 1.0;  // the default view: 57° round from the front towards the humanoid's left (+X)
  const place = (extra) => {  // the presets, for the humanoid and ``extra`` metres more along +X
    const cx = c[0] + extra / 2;
    const dd = Math.max(d, (0.7 * (hi[0] - lo[0] + extra)) / Math.tan(fov / 2));
    return {
      default: [[cx + dd * Math.sin(a), c[1], c[2] + dd * Math.cos(a)], [0, 1, 0, a]],
      front: [[cx, c[1], c[2] + dd], [0, 1, 0, 0]],
      side: [[cx + dd, c[1], c[2]], [0, 1, 0, Math.PI / 2]],
      top: [[cx, c[1] + dd, c[2]], [1, 0, 0, -Math.PI / 2]],
      center: [cx, c[1], c[2]],
    };
  };
  const presets = place(0);
  const views = {};
  // The viewpoints ride on a rig that follows the walking root when "follow" is on.
  const rig = scene.createNode("Transform");
  for (const [name, [pos, rot]] of Object.entries(presets)) {
    if (name === "center") continue;
    const vp = scene.createNode("Viewpoint");
    vp.description = name;
    vp.position = new X3D.SFVec3f(...pos);
    vp.orientation = new X3D.SFRotation(...rot);
    vp.fieldOfView = fov;
    vp.centerOfRotation = new X3D.SFVec3f(...c);
    rig.children.push(vp);
    views[name] = vp;
  }
  scene.addRootNode(rig);
  state.rig = rig;
  const follow = (moved) => {
    if (!$("follow").checked) return;
    const t = rig.translation;
    if (Math.abs(t.x - moved[0]) + Math.abs(t.z - moved[2]) > 1e-4) rig.translation = new X3D.SFVec3f(moved[0], 0, moved[2]);
  };
  $("follow").onchange = () => {
    if (!$("follow").checked) rig.translation = new X3D.SFVec3f(0, 0, 0);
    else if (state.moved) follow(state.moved);
  };
  const show = (name) => {
    // Bound again from another view, a viewpoint drops the user's navigation offsets.
    if (browser.activeViewpoint === views[name]) views[name === "front" ? "side" : "front"].set_bind = true;
    views[name].set_bind = true;
    state.view = name;
    for (const v of ["front", "side", "top"]) $(`view-${v}`).classList.toggle("active", v === name);
  };
  show("default");
  for (const name of ["front", "side", "top"]) $(`view-${name}`).onclick = () => show(name);
  $("view-reset").onclick = () => show("default");
  state.showView = show;
  const frame = (extra) => {
    const p = place(extra);
    for (const [name, vp] of Object.entries(views)) {
      vp.position = new X3D.SFVec3f(...p[name][0]);
      vp.centerOfRotation = new X3D.SFVec3f(...p.center);
    }
    show(state.view || "default");
  };

  const lineShape = (points, counts, color) => {
    const shape = scene.createNode("Shape");
    const app = scene.createNode("Appearance");
    const mat = scene.createNode("Material");
    mat.emissiveColor = new X3D.SFColor(...color);
    mat.diffuseColor = new X3D.SFColor(0, 0, 0);
    app.material = mat;
    shape.appearance = app;
    const lines = scene.createNode("LineSet");
    const coord = scene.createNode("Coordinate");
    coord.point = new X3D.MFVec3f(...points.map((p) => new X3D.SFVec3f(...p)));
    lines.coord = coord;
    lines.vertexCount = new X3D.MFInt32(...counts);
    shape.geometry = lines;
    return shape;
  };
  const switched = (node, on) => {
    const sw = scene.createNode("Switch");
    sw.children = new X3D.MFNode(node);
    sw.whichChoice = on ? 0 : -1;
    return sw;
  };

  // Floor grid: 16 m square (room to walk), 50 cm apart, at the humanoid's lowest point; its size follows the
  // humanoid's (a figure of 1.8 m gets 16 m).
  const pts = [];
  const cell = Math.max(0.05, 0.5 * height / 1.8), half = 16 * cell;
  for (let k = -16; k <= 16; k++) {
    const v = k * cell;
    pts.push([c[0] + v, lo[1], c[2] - half], [c[0] + v, lo[1], c[2] + half], [c[0] - half, lo[1], c[2] + v], [c[0] + half, lo[1], c[2] + v]);
  }
  const grid = switched(lineShape(pts, Array(pts.length / 2).fill(2), [0.35, 0.4, 0.45]), true);
  scene.addRootNode(grid);
  $("show-grid").onchange = () => { grid.whichChoice = $("show-grid").checked ? 0 : -1; };
  state.grid = grid;

  // Skeleton overlay and the names under the pointer.
  const bones = [];
  const seen = new Set();
  const materials = new Map();  // Material -> its own transparency
  for (const name of config.joints) {
    const joint = named("hanim_" + name);
    if (!joint || seen.has(joint)) continue;
    seen.add(joint);
    const from = joint.center;
    const segs = [];
    let segment = null;
    for (const child of joint.children) {
      if (!child) continue;
      const type = child.getNodeTypeName();
      if (type === "HAnimJoint") {
        const t = child.translation, cc = child.center;
        segs.push([from.x, from.y, from.z], [t.x + cc.x, t.y + cc.y, t.z + cc.z]);
      } else if (type === "HAnimSegment") {
        segment = segment || child;
        collectMaterials(child, materials);
        const touch = scene.createNode("TouchSensor");
        touch.description = name;
        touch.addFieldCallback("hanim-hover", "isOver", (over) => {
          const label = $("hover");
          if (over) { label.textContent = name; label.hidden = false; state.hover = name; }
          else if (state.hover === name) { label.hidden = true; state.hover = null; }
        });
        child.children.push(touch);
      }
    }
    if (segs.length && segment) {  // X_ITE draws a joint's segments and joints only: the lines go in its segment
      const sw = switched(lineShape(segs, Array(segs.length / 2).fill(2), [1.0, 0.8, 0.1]), false);
      segment.children.push(sw);
      bones.push(sw);
    }
  }
  $("show-skeleton").onchange = () => {
    const on = $("show-skeleton").checked;
    for (const sw of bones) sw.whichChoice = on ? 0 : -1;
    for (const [mat, own] of materials) mat.transparency = on ? Math.max(own, 0.65) : own;
  };
  state.bones = bones.length;
  state.skeletonShown = () => bones.length > 0 && bones.every((sw) => sw.whichChoice === 0);
  return { frame, follow };
}

function collectMaterials(node, out, depth = 0) {
  if (!node || depth > 16) return;
  const type = node.getNodeTypeName();
  if (type === "Shape") {
    const mat = node.appearance && node.appearance.material;
    if (mat && "transparency" in mat && !out.has(mat)) out.set(mat, mat.transparency);
    return;
  }
  let kids = null;
  try { kids = node.children; } catch (e) { return; }
  if (kids) for (const k of kids) collectMaterials(k, out, depth + 1);
}

// With software WebGL (SwiftShader: headless, no GPU) every rendered frame costs the page's
// main thread tens of milliseconds, during which frames from the WebSocket wait. There the
// page renders without multisampling and at most 30 times a second; URL parameters
// (?multisampling=N&fps=N) override either way.
function tuneForRenderer(browser) {
  const params = new URLSearchParams(location.search);
  let software = false;
  try {
    const gl = document.createElement("canvas").getContext("webgl2") || document.createElement("canvas").getContext("webgl");
    const info = gl && gl.getExtension("WEBGL_debug_renderer_info");
    const renderer = info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : "";
    software = /swiftshader|llvmpipe|software/i.test(renderer);
    state.renderer = renderer;
  } catch (e) { /* no WebGL details: keep the defaults */ }
  const ms = params.get("multisampling") ?? (software ? "0" : null);
  const fps = params.get("fps") ?? (software ? "30" : null);
  if (ms !== null) browser.setBrowserOption("Multisampling", Number(ms));
  if (fps !== null) browser.setBrowserOption("MaximumFrameRate", Number(fps));
  state.software = software;
  // X_ITE's own bubble (the bound viewpoint's name) slides in at the canvas's right edge, under the side
  // panels; the page's view buttons say which view is on instead.
  browser.setBrowserOption("Notifications", false);
}

// A humanoid with its motion (hanim-export's X3D, or a recording hanim-view turned into one): the
// page plays it itself, with play/pause, a speed and a time slider. An HAnimMotion is driven by its
// frameIndex, a TimeSensor's interpolators by set_fraction; their own clocks are stopped.
function setupTimeline(scene, named, root, follow, syncJoints) {
  const motion = named("hanim_motion");
  const clock = motion ? null : named("hanim_motion_clock");
  if (!motion && !clock) return;
  let duration, frames = 0, interps = [];
  if (motion) {
    motion.enabled = false;
    frames = motion.frameCount;
    duration = Math.max(frames - 1, 1) * motion.frameDuration;
  } else {
    clock.enabled = false;
    duration = clock.cycleInterval;
    interps = state.config.joints.map((n) => named(`hanim_${n}_motion`)).filter((x) => x);
  }
  const tl = state.timeline = { duration, frames, t: 0, playing: false, speed: 1 };
  let setAt = 0;  // when the time was last set: for half a second the joint controls follow the pose it gives
  tl.setTime = (t) => {
    setAt = performance.now();
    tl.t = Math.min(Math.max(t, 0), duration);
    if (motion) motion.frameIndex = Math.round(tl.t / motion.frameDuration);
    else interps.forEach((i) => { i.set_fraction = duration > 0 ? tl.t / duration : 0; });
    $("scrub").value = String(Math.round(1000 * tl.t / (duration || 1)));
    $("time").textContent = `${tl.t.toFixed(2)} / ${duration.toFixed(2)} s`;
  };
  tl.play = () => { tl.playing = true; $("play").textContent = "pause"; };
  tl.pause = () => { tl.playing = false; $("play").textContent = "play"; };
  $("timeline").hidden = false;
  $("play").onclick = () => (tl.playing ? tl.pause() : tl.play());
  $("speed").onchange = () => { tl.speed = parseFloat($("speed").value) || 1; };
  $("scrub").oninput = () => { tl.pause(); tl.setTime(duration * parseInt($("scrub").value, 10) / 1000); };
  let last = performance.now();
  const step = (now) => {
    const dt = (now - last) / 1000;
    last = now;
    if (tl.playing) tl.setTime(tl.t + dt * tl.speed >= duration ? 0 : tl.t + dt * tl.speed);
    // X_ITE moves the joints on its next frames (at 30 a second or fewer in software rendering)
    if (syncJoints && now - setAt < 500) syncJoints();
    if (root) {  // a motion that walks: the camera follows the root joint's translation
      const p = state.config.placement, t = root.translation;
      state.moved = [(t.x - p.root[0]) * p.scale, (t.y - p.root[1]) * p.scale, (t.z - p.root[2]) * p.scale];
      follow(state.moved);
    }
    requestAnimationFrame(step);
  };
  tl.setTime(0);
  requestAnimationFrame(step);
}

function buildJointControls(names, setJoint) {
  const panel = $("joints");
  panel.hidden = false;
  const controls = [];  // per joint: its three inputs, their labels and values
  for (const name of names) {
    const box = document.createElement("div");
    box.className = "joint";
    const label = document.createElement("label");
    label.textContent = name;
    box.appendChild(label);
    const values = [0, 0, 0], inputs = [], outs = [];
    controls.push({ name, values, inputs, outs });
    ["x", "y", "z"].forEach((axis, k) => {
      const row = document.createElement("div");
      row.className = "axis";
      const input = document.createElement("input");
      Object.assign(input, { type: "range", min: -180, max: 180, step: 1, value: 0 });
      input.dataset.joint = name;
      input.dataset.axis = axis;
      const out = document.createElement("span");
      out.textContent = "0°";
      inputs.push(input);
      outs.push(out);
      input.oninput = () => {
        if (state.timeline && state.timeline.playing) state.timeline.pause();  // the user takes the joint
        values[k] = Number(input.value);
        out.textContent = `${input.value}°`;
        setJoint(name, ...eulerToRotation(values[0], values[1], values[2]));
      };
      const tag = document.createElement("span");
      tag.textContent = axis;
      row.append(tag, input, out);
      box.appendChild(row);
    });
    panel.appendChild(box);
  }
  // The controls show the joints' rotations as an animation moves them.
  return () => {
    for (const c of controls) {
      const r = state.rotationOf(c.name);
      if (!r) continue;
      rotationToEuler(...r).forEach((v, k) => {
        const deg = Math.round(v);
        c.values[k] = deg;
        if (c.inputs[k].value !== String(deg)) { c.inputs[k].value = String(deg); c.outs[k].textContent = `${deg}°`; }
      });
    }
  };
}

main().catch((e) => { state.errors.push(String(e && e.stack || e)); console.error(e); });
