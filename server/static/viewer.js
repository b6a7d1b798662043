// Shows the frames the server composites for one room and character on a canvas.
// Protocol v1, /v1/obs: text {"type":"stage",width,height}, binary (u32 LE state id + PNG) once per
// state, then text {"type":"frame","state":id,...} per output frame. The server encodes each
// state once for every viewer; this page decodes each once and keeps the bitmaps.
(function () {
  "use strict";

  function wsUrl(path, params) {
    const u = new URL(path, location.href);
    u.protocol = location.protocol === "https:" ? "wss:" : "ws:";
    for (const [k, v] of Object.entries(params)) if (v) u.searchParams.set(k, v);
    return u.href;
  }

  function Viewer(canvas, opts) {
    const ctx = canvas.getContext("2d");
    const state = {
      connected: false, stage: null, shown: [], frames: 0, lastError: null, reconnects: 0,
      sprites: new Map(),  // state id -> Promise<ImageBitmap>
    };
    let backoffMs = 250;
    let seq = 0;
    let ws = null;
    let stopped = false;

    function status(text) { if (opts.onStatus) opts.onStatus(text, state); }

    async function show(msg) {
      const mine = ++seq;
      const bitmap = state.sprites.get(msg.state);
      if (!bitmap) return;  // a state always arrives before its first frame; be safe anyway
      const bmp = await bitmap;
      if (mine !== seq) return;  // a newer frame came while this one decoded
      ctx.clearRect(0, 0, canvas.width, canvas.height);
      ctx.drawImage(bmp, 0, 0);
      state.frames++;
      state.shown.push({state: msg.state, mouth: msg.mouth, eyes_closed: msg.eyes_closed, frame: msg.frame,
                        at_ms: performance.now()});
      if (state.shown.length > 5000) state.shown.splice(0, 1000);
      if (opts.onFrame) opts.onFrame(msg, state);
    }

    function connect() {
      if (stopped) return;
      ws = new WebSocket(wsUrl("/v1/obs", {room: opts.room, character: opts.character, token: opts.token}));
      ws.binaryType = "arraybuffer";
      ws.onopen = () => { state.connected = true; backoffMs = 250; status("connected"); };
      ws.onmessage = (ev) => {
        if (typeof ev.data !== "string") {
          const id = new DataView(ev.data).getUint32(0, true);
          const blob = new Blob([new Uint8Array(ev.data, 4)], {type: "image/png"});
          state.sprites.set(id, createImageBitmap(blob));
          return;
        }
        const msg = JSON.parse(ev.data);
        if (msg.type === "stage") {
          // State ids belong to one server run: a restarted server numbers them anew.
          state.sprites.clear();
          state.stage = msg;
          if (canvas.width !== msg.width || canvas.height !== msg.height) {
            canvas.width = msg.width;
            canvas.height = msg.height;
          }
          if (opts.onStage) opts.onStage(msg, state);
        } else if (msg.type === "frame") {
          show(msg);
        } else if (msg.type === "error") {
          state.lastError = msg;
          status(msg.code + ": " + msg.message);
          // A setup problem (bad name) does not fix itself: retry slowly.
          if (["unknown_character", "bad_character", "bad_room", "unauthorized"].includes(msg.code)) backoffMs = 10000;
        }
      };
      ws.onclose = () => {
        state.connected = false;
        if (stopped) return;
        status("reconnecting");
        state.reconnects++;
        const delay = backoffMs * (0.8 + 0.4 * Math.random());
        backoffMs = Math.min(backoffMs * 2, 10000);
        setTimeout(connect, delay);
      };
    }

    connect();
    return {state, close() { stopped = true; if (ws) ws.close(); }};
  }

  window.L2D = {Viewer, wsUrl};
})();
