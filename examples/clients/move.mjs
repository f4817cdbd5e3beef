#!/usr/bin/env node
// A minimal wosplan client in plain JavaScript (Node >= 18): the wire contract v1 over HTTP with
// the built-in fetch, and over the WebSocket /v1/ws with the built-in WebSocket (Node >= 22, or
// Node 20 with --experimental-websocket) or the `ws` package when it is installed. No wosplan code.
//
//   node examples/clients/move.mjs [URL] [ROBOT]        (default http://127.0.0.1:8080 fr3)
//   WOSPLAN_TOKEN=... node examples/clients/move.mjs    (a daemon with a token)
//
// It reads the robot's pose, draws a small 3-waypoint triangle (5 cm) with one rt-move-cartesian
// request, waits for it (advancing the clock of a lockstep daemon, `wosplan serve --clock
// lockstep`), prints the motion's status, then does one get-state and one single-waypoint move over
// the WebSocket. Exits 1 on any error answer.

const url = (process.argv[2] ?? process.env.WOSPLAN_URL ?? "http://127.0.0.1:8080").replace(/\/$/, "");
const robot = process.argv[3] ?? "fr3";
const token = process.env.WOSPLAN_TOKEN;
const headers = { "Content-Type": "application/json", ...(token ? { Authorization: `Bearer ${token}` } : {}) };

async function call(method, path, body) {
  const res = await fetch(url + path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  const data = await res.json();
  if (!res.ok) throw new Error(`${method} ${path}: ${res.status} ${data.error?.code}: ${data.error?.message}`);
  return data;
}

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

// Let `seconds` of robot-clock time pass: advance a lockstep daemon, or just wait on a real-time one.
async function wait(lockstep, seconds) {
  if (lockstep) await call("POST", "/v1/sim/advance", { seconds });
  else await sleep(seconds * 1000);
}

async function openWebSocket(wsUrl) {
  let WS = globalThis.WebSocket;
  if (!WS) {
    try {
      WS = (await import("ws")).default;
    } catch {
      return null;
    }
  }
  const ws = new WS(wsUrl, token ? { headers: { Authorization: `Bearer ${token}` } } : undefined);
  await new Promise((resolve, reject) => {
    ws.onopen = resolve;
    ws.onerror = (e) => reject(new Error(`WebSocket ${wsUrl}: ${e.message ?? "connection failed"}`));
  });
  return ws;
}

// One request over the WebSocket envelope; resolves with its reply (pushed topic frames are ignored).
function request(ws, id, robotId, type, payload) {
  return new Promise((resolve) => {
    ws.onmessage = (ev) => {
      const msg = JSON.parse(typeof ev.data === "string" ? ev.data : ev.data.toString());
      if (msg.id === id) resolve(msg);
    };
    ws.send(JSON.stringify({ id, robot_id: robotId, type, payload }));
  });
}

async function main() {
  const { robots } = await call("GET", "/v1/robots");
  console.log("robots:", robots.map((r) => `${r.id} (${r.model}, ${r.dof} joints, ${r.control_hz} Hz)`).join(", "));
  let lockstep = false;
  const sim = await fetch(url + "/v1/sim", { headers });
  if (sim.ok) lockstep = (await sim.json()).clock === "lockstep";
  console.log("clock:", lockstep ? "lockstep (this client advances it)" : "real time");

  const state = await call("GET", `/v1/robots/${robot}/state`);
  const [x, y, z, ...rpy] = state.pose;
  console.log(`${robot} pose: [${state.pose.map((v) => v.toFixed(4)).join(", ")}]`);

  // HTTP: a 5 cm triangle in the horizontal plane, 3 waypoints of 0.5 s, back where it started
  const triangle = [[x, y + 0.05, z], [x + 0.05, y, z], [x, y, z]];
  const answer = await call("POST", `/v1/robots/${robot}/rt-move-cartesian`, {
    waypoints: triangle.map((p) => ({ pose: [...p, ...rpy], duration: 0.5 })),
    on_infeasible: "reject",
  });
  console.log(`move ${answer.motion_id}: starts ${answer.start_time.toFixed(3)} s, lasts ${answer.duration} s, ` +
              `plan ${answer.timing.plan_ms.toFixed(2)} ms, IK ${answer.timing.ik_ms.toFixed(2)} ms`);
  await wait(lockstep, answer.duration + 0.1);
  const motion = await call("GET", `/v1/robots/${robot}/motions/${answer.motion_id}`);
  console.log(`motion ${motion.id}: ${motion.status}, max tracking error ${motion.max_tracking_error}`);
  if (motion.status !== "succeeded") throw new Error(`the motion ended ${motion.status}`);

  // WebSocket: get-state, then a single-waypoint move 3 cm up and back down
  const ws = await openWebSocket(url.replace(/^http/, "ws") + "/v1/ws" + (token ? `?token=${token}` : ""));
  if (!ws) {
    console.log("WebSocket part skipped: no built-in WebSocket in this Node (try Node >= 22, " +
                "node --experimental-websocket, or `npm install ws`)");
    return;
  }
  const st = await request(ws, 1, robot, "get-state", {});
  console.log(`ws get-state: ok=${st.ok}, t=${st.result.time.toFixed(3)} s`);
  for (const [id, dz] of [[2, 0.03], [3, 0.0]]) {
    const r = await request(ws, id, robot, "rt-move-cartesian", {
      waypoints: [{ pose: [x, y, z + dz, ...rpy], duration: 0.6 }],
      on_infeasible: "tail",
    });
    if (!r.ok) throw new Error(`ws move: ${r.error.code}: ${r.error.message}`);
    console.log(`ws move ${r.result.motion_id}: ok, lasts ${r.result.duration} s`);
    await wait(lockstep, r.result.duration + 0.1);
  }
  ws.close();
}

main().catch((err) => {
  console.error("error:", err.message);
  process.exit(1);
});
