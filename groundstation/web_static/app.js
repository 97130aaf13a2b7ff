// coopmav web view: plan geometry and fleet snapshots from /ws (groundstation/web.py).
"use strict";
(function () {
  const SVG = "http://www.w3.org/2000/svg";
  const WINDOW_S = 60;  // plotted history (s of mission time)
  const PLOT_PERIOD_MS = 250;  // plots redraw at 4 Hz; numbers and the map at every frame
  const PLOTS = ["gamma", "gamma_dot", "e_p_m", "link_age_s"];
  const $ = (id) => document.getElementById(id);
  // What the page has received (read by the browser test and handy in the console).
  const view = window.coopmav = { frames: 0, bytes: 0, t: null, plan: null, state: null };
  let rows = {}, marks = {}, colors = {}, series = {}, drawPending = false, lastDraw = 0;
  let lastSaid = null;

  const color = (i) => `hsl(${(i * 137.508) % 360}, 70%, 45%)`;
  const fmt = (x, d) => (x === null || x === undefined ? "—" : x.toFixed(d));
  function el(tag, attrs, parent) {
    const e = document.createElementNS(SVG, tag);
    for (const k in attrs) e.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(e);
    return e;
  }
  const pts = (ring) => ring.map((p) => `${p[0]},${-p[1]}`).join(" ");

  function showPlan(plan) {
    view.plan = plan;
    $("mission").textContent = `coopmav — ${plan.mission}`;
    for (const g of ["obstacles", "paths", "tethers", "targets", "vehicles"]) $(g).replaceChildren();
    const tbody = document.querySelector("#fleet tbody");
    tbody.replaceChildren();
    rows = {}; marks = {}; colors = {}; series = {};
    let xs = [], ys = [];
    plan.obstacles_enu.forEach((ring) => {
      el("polygon", { class: "obstacle", points: pts(ring) }, $("obstacles"));
      ring.forEach((p) => { xs.push(p[0]); ys.push(p[1]); });
    });
    plan.vehicles.forEach((v, i) => {
      const c = colors[v.id] = color(i);
      el("polyline", { class: "path", stroke: c, points: pts(v.path_enu) }, $("paths"));
      v.path_enu.forEach((p) => { xs.push(p[0]); ys.push(p[1]); });
      const tr = document.createElement("tr");
      tr.dataset.id = v.id;
      tr.innerHTML = "<td class='swatch'></td>" + "<td></td>".repeat(9);
      tr.cells[0].style.borderLeftColor = c;
      tr.cells[0].textContent = v.id;
      tbody.appendChild(tr);
      rows[v.id] = tr;
      series[v.id] = { t: [], gamma: [], gamma_dot: [], e_p_m: [], link_age_s: [] };
    });
    const x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
    const span = Math.max(x1 - x0, y1 - y0, 1), m = 0.08 * span;
    $("map").setAttribute("viewBox", `${x0 - m} ${-y1 - m} ${x1 - x0 + 2 * m} ${y1 - y0 + 2 * m}`);
    const r = 0.012 * span;
    plan.vehicles.forEach((v) => {
      const c = colors[v.id];
      marks[v.id] = {
        tether: el("line", { class: "tether", stroke: c, visibility: "hidden" }, $("tethers")),
        target: el("circle", { class: "target", stroke: c, r: 1.4 * r, visibility: "hidden" }, $("targets")),
        vehicle: el("circle", { class: "vehicle", fill: c, r: r, "data-id": v.id, visibility: "hidden" }, $("vehicles")),
      };
    });
  }

  function place(e, p, attrs) {
    if (!p) { e.setAttribute("visibility", "hidden"); return; }
    e.setAttribute("visibility", "visible");
    for (const k in attrs) e.setAttribute(k, attrs[k](p));
  }

  function showState(s) {
    view.frames += 1; view.t = s.t; view.state = s;
    $("t").textContent = fmt(s.t, 2);
    $("source").textContent = s.source;
    $("progress-bar").style.width = `${(100 * s.progress).toFixed(1)}%`;
    $("progress-text").textContent = `${(100 * s.progress).toFixed(1)} %`;
    $("link-age-caption").textContent = s.source === "live"
      ? "link age (s): since the last autopilot heartbeat"
      : "link age (s): of the position sample each cycle used";
    for (const v of s.vehicles) {
      const tr = rows[v.id], mk = marks[v.id];
      if (!tr) continue;
      const cells = [v.phase, v.mode, v.armed ? "yes" : "no", v.failsafe ? "YES" : "no",
        fmt(v.gamma, 2), fmt(v.gamma_dot, 3), fmt(v.e_p_m, 2), fmt(v.link_age_s, 2),
        v.neighbours === null ? "—" : String(v.neighbours)];
      cells.forEach((text, k) => { if (tr.cells[k + 1].textContent !== text) tr.cells[k + 1].textContent = text; });
      tr.classList.toggle("failsafe", v.failsafe);
      tr.classList.toggle("lost", v.lost);
      tr.title = [v.reason && `coopmav: ${v.reason}`, v.px4_warning && `PX4: ${v.px4_warning}`]
        .filter(Boolean).join(" — ");
      place(mk.vehicle, v.p_enu, { cx: (p) => p[0], cy: (p) => -p[1] });
      place(mk.target, v.p_d_enu, { cx: (p) => p[0], cy: (p) => -p[1] });
      place(mk.tether, v.p_enu && v.p_d_enu ? [v.p_enu, v.p_d_enu] : null,
        { x1: (q) => q[0][0], y1: (q) => -q[0][1], x2: (q) => q[1][0], y2: (q) => -q[1][1] });
      const h = series[v.id];
      if (h.t.length && s.t < h.t[h.t.length - 1]) for (const k in h) h[k].length = 0;  // replay looped
      h.t.push(s.t);
      for (const k of PLOTS) h[k].push(v[k]);
      while (h.t.length && h.t[0] < s.t - WINDOW_S) for (const k in h) h[k].shift();
    }
    const newest = s.messages[s.messages.length - 1];
    const said = newest ? `${s.messages.length} ${newest.t} ${newest.id} ${newest.text}` : "";
    if (said !== lastSaid) { lastSaid = said; showMessages(s.messages); }
    if (!drawPending && performance.now() - lastDraw >= PLOT_PERIOD_MS) {
      drawPending = true;
      requestAnimationFrame(draw);
    }
  }

  function showMessages(messages) {
    $("messages").replaceChildren(...messages.slice().reverse().map((m) => {
      const li = document.createElement("li");
      li.textContent = `t ${fmt(m.t, 1)}  vehicle ${m.id} ${m.source} ${m.level}: ${m.text}`;
      if (m.warning) li.className = "warning";
      return li;
    }));
  }

  function draw() {
    drawPending = false;
    lastDraw = performance.now();
    for (const key of PLOTS) {
      const cv = $(`plot-${key}`), g = cv.getContext("2d"), W = cv.width, H = cv.height;
      g.clearRect(0, 0, W, H);
      let t0 = Infinity, t1 = -Infinity, lo = Infinity, hi = -Infinity;
      for (const id in series) {
        const h = series[id];
        h[key].forEach((y, k) => {
          if (y === null) return;
          t0 = Math.min(t0, h.t[k]); t1 = Math.max(t1, h.t[k]);
          lo = Math.min(lo, y); hi = Math.max(hi, y);
        });
      }
      g.fillStyle = "#667"; g.font = "10px sans-serif";
      if (!isFinite(lo)) { g.fillText("no data yet", 40, H / 2); continue; }
      if (hi - lo < 1e-6) { hi += 0.5; lo -= 0.5; }
      if (t1 - t0 < 1e-6) t1 = t0 + 1;
      const L = 44, R = 6, T = 6, B = 16;
      const X = (t) => L + (t - t0) / (t1 - t0) * (W - L - R);
      const Y = (y) => T + (hi - y) / (hi - lo) * (H - T - B);
      g.strokeStyle = "#ccd"; g.strokeRect(L, T, W - L - R, H - T - B);
      g.fillText(hi.toPrecision(3), 2, T + 8); g.fillText(lo.toPrecision(3), 2, H - B);
      g.fillText(`t ${t0.toFixed(1)} s`, L, H - 3); g.fillText(`${t1.toFixed(1)} s`, W - R - 40, H - 3);
      for (const id in series) {
        const h = series[id];
        g.strokeStyle = colors[id]; g.lineWidth = 1.2; g.beginPath();
        let pen = false;
        h[key].forEach((y, k) => {
          if (y === null) { pen = false; return; }
          if (pen) g.lineTo(X(h.t[k]), Y(y)); else g.moveTo(X(h.t[k]), Y(y));
          pen = true;
        });
        g.stroke();
      }
    }
  }

  function connect() {
    const ws = new WebSocket(`ws://${location.host}/ws`);
    ws.onopen = () => { $("status").textContent = "connected"; $("status").className = "tag ok"; };
    ws.onmessage = (ev) => {
      const msg = JSON.parse(ev.data);
      view.bytes += ev.data.length;
      if (msg.type === "plan") showPlan(msg.plan);
      else if (msg.type === "state" && view.plan) showState(msg.state);
    };
    ws.onclose = () => {
      $("status").textContent = "disconnected (run ended?) — retrying";
      $("status").className = "tag bad";
      setTimeout(connect, 1000);
    };
  }
  connect();
})();
