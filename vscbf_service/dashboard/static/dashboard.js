// vscbf dashboard page: polls /api/poll at the server's poll period (25 Hz by default),
// keeps a bounded window of samples per plot, and redraws after every poll.
"use strict";

(function () {
  const $ = (id) => document.getElementById(id);
  const COLORS = ["#4c9bea", "#e5a13a", "#5cc17a", "#c873e0", "#e36b6b", "#46c6c6", "#c9c24a", "#a0a0a0"];
  const FAST_WINDOW_S = 60;       // windows up to this append live samples; longer ones re-read history
  const HISTORY_REFRESH_MS = 2000;
  const MAX_SAMPLES = 20000;      // client-side bound of the live buffer
  const MAX_EVENT_ROWS = 200;
  const SERVER_TIMEOUT_MS = 1000;

  const S = {
    pollMs: 40, staleAfterS: 0.5, robot: null, generation: 0, cursor: -1, eventCursor: -1,
    windowS: 30, samples: [], imageIndex: -1, lastHistoryMs: 0, historyBusy: false,
    lastOkMs: 0, pollTimes: [], polls: 0, failures: 0, commands: { enabled: false, reason: "" },
    latest: null,
  };
  const stats = { polls: 0, rateHz: 0, failures: 0, lastPollMs: 0, draws: 0 };
  window.vscbf = { state: S, stats: stats };

  const plots = {
    h: new TimePlot($("plot-h"), { title: "h_i(t), barrier per obstacle", unit: "m", zeroLine: true,
      zeroLabel: "h = 0 (boundary of the safe set)" }),
    dy: new TimePlot($("plot-dy"), { title: "‖Δy‖(t), pixel error", unit: "px", zeroLine: true, zeroLabel: "" }),
    solve: new TimePlot($("plot-solve"), { title: "solve time", unit: "ms", zeroLine: true, zeroLabel: "",
      legend: false }),
    u: [0, 1, 2, 3, 4, 5].map((j) => new TimePlot($("plot-u-" + j), { title: "joint " + (j + 1), unit: "rad/s",
      zeroLine: true, zeroLabel: "", minSpan: 1e-3 })),
  };
  window.vscbf.plots = plots;

  const fmt = (v, digits, unit) => (v === null || v === undefined || !isFinite(v)) ? "–"
    : Number(v).toFixed(digits) + (unit ? " " + unit : "");
  const fmtVec = (v, digits) => Array.isArray(v) ? "[" + v.map((x) => fmt(x, digits)).join(", ") + "]" : "–";
  const setText = (id, text) => { const el = $(id); if (el.textContent !== text) el.textContent = text; };
  const setBadge = (id, text, kind) => {
    const el = $(id);
    if (el.textContent !== text) el.textContent = text;
    const cls = "badge " + kind;
    if (el.className !== cls) el.className = cls;
  };
  const fmtAge = (s) => s === null || s === undefined ? "–" : s < 10 ? s.toFixed(2) + " s" : s.toFixed(0) + " s";

  // -- robots and windows --------------------------------------------------------------------
  function robotFromHash() {
    const m = /robot=([A-Za-z0-9_.-]+)/.exec(location.hash);
    return m ? m[1] : null;
  }

  function selectRobot(name) {
    if (name === S.robot) return;
    S.robot = name || null;
    S.generation++;
    S.cursor = -1; S.eventCursor = -1; S.samples = []; S.imageIndex = -1; S.latest = null;
    S.lastHistoryMs = 0;
    $("events").tBodies[0].innerHTML = "";
    $("thumb").hidden = true; $("thumb-none").hidden = false;
    if (S.robot) { history.replaceState(null, "", "#robot=" + S.robot); loadHistory(); }
    drawPlots();
  }

  function updateRobotList(robots) {
    const sel = $("robot-select");
    const names = robots.map((r) => r.robot);
    const have = Array.from(sel.options).map((o) => o.value).filter((v) => v);
    if (names.join("\n") !== have.join("\n")) {
      sel.innerHTML = "";
      if (!names.length) sel.add(new Option("(none yet)", ""));
      for (const r of robots) sel.add(new Option(r.robot, r.robot));
    }
    for (const opt of sel.options) {
      const r = robots.find((x) => x.robot === opt.value);
      if (r) {
        const label = r.robot + (r.alive === false ? " (offline)" : r.stale ? " (stale)" : "");
        if (opt.text !== label) opt.text = label;
      }
    }
    if (!S.robot && names.length) {
      const wanted = robotFromHash();
      const pick = names.includes(wanted) ? wanted
        : (robots.find((r) => r.alive && !r.stale) || robots[0]).robot;
      selectRobot(pick);
    }
    if (S.robot && sel.value !== S.robot && names.includes(S.robot)) sel.value = S.robot;
  }

  async function loadHistory() {
    if (!S.robot || S.historyBusy) return;
    S.historyBusy = true;
    const gen = S.generation, windowS = S.windowS;
    try {
      const width = Math.max(200, Math.round($("plot-h").clientWidth));
      const r = await fetch("/api/history?robot=" + encodeURIComponent(S.robot) + "&window_s=" + windowS
        + "&max_points=" + (windowS > FAST_WINDOW_S ? width : MAX_SAMPLES));
      if (!r.ok) return;
      const h = await r.json();
      if (gen !== S.generation || windowS !== S.windowS) return;
      S.samples = h.samples;
      S.cursor = h.cursor;
      S.lastHistoryMs = performance.now();
    } catch (e) {
      /* the poll loop reports the server as unreachable */
    } finally {
      S.historyBusy = false;
    }
  }

  function appendSamples(rows) {
    if (!rows.length) return;
    const last = S.samples.length ? S.samples[S.samples.length - 1].t_s : -Infinity;
    if (rows[0].t_s < last) S.samples = [];  // the service restarted: its clock went back
    for (const r of rows) S.samples.push(r);
    const tEnd = S.samples[S.samples.length - 1].t_s;
    let cut = 0;
    while (cut < S.samples.length && S.samples[cut].t_s < tEnd - S.windowS) cut++;
    cut = Math.max(cut, S.samples.length - MAX_SAMPLES);
    if (cut > 0) S.samples.splice(0, cut);
  }

  // -- drawing ---------------------------------------------------------------------------
  function drawPlots() {
    const rows = S.samples;
    const tEnd = rows.length ? rows[rows.length - 1].t_s : null;
    const xs = rows.map((r) => r.t_s);
    const names = [];
    for (const r of rows) for (const n in r.h_m) if (!names.includes(n)) names.push(n);
    plots.h.draw(names.map((n, k) => ({ name: n, color: COLORS[k % COLORS.length],
      xs: xs, ys: rows.map((r) => (n in r.h_m ? r.h_m[n] : null)) })), tEnd, S.windowS);
    plots.dy.draw([{ name: "‖Δy‖", color: "#4c9bea", xs: xs, ys: rows.map((r) => r.dy_norm_px) }],
      tEnd, S.windowS);
    plots.solve.draw([{ name: "solve", color: "#c873e0", xs: xs,
      ys: rows.map((r) => (r.solve_time_s === null ? null : 1000 * r.solve_time_s)) }], tEnd, S.windowS);
    plots.u.forEach((p, j) => p.draw([
      { name: "u_nom", color: "#e5a13a", dash: [5, 3], xs: xs,
        ys: rows.map((r) => (r.u_nom_rad_s && r.u_nom_rad_s.length > j ? r.u_nom_rad_s[j] : null)) },
      { name: "u", color: "#4c9bea", xs: xs,
        ys: rows.map((r) => (r.u_rad_s && r.u_rad_s.length > j ? r.u_rad_s[j] : null)) },
    ], tEnd, S.windowS));
    stats.draws++;
  }

  function showState(st) {
    if (!st) return;
    setText("v-y", fmtVec(st.y_px, 1) + (st.y_px ? " px" : ""));
    setText("v-yd", fmtVec(st.y_d_px, 1) + (st.y_d_px ? " px" : ""));
    setText("v-dy", fmtVec(st.dy_px, 1) + (st.dy_px ? " px" : ""));
    const dy = Array.isArray(st.dy_px) && st.dy_px.length === 2 && st.dy_px[0] !== null
      ? Math.hypot(st.dy_px[0], st.dy_px[1]) : null;
    setText("v-dynorm", fmt(dy, 2, "px"));
    const task = $("task-state");
    setText("task-state", st.task_state || "–");
    const cls = "task-state " + String(st.task_state || "").toLowerCase();
    if (task.className !== cls) task.className = cls;
    setText("v-phase", st.phase || "–");
    setText("v-mode", st.filter_mode || "–");
    setText("v-ok", st.ok ? "ok" : "zero: " + (st.reason || "?"));
    setText("v-latency", fmt(st.loop_latency_s === null ? null : 1000 * st.loop_latency_s, 1, "ms"));
    setText("v-solver", st.solver_status || "–");
    setText("v-iter", st.solver_iterations === undefined ? "–" : String(st.solver_iterations));
    setText("v-slack", fmt(st.slack_m_s, 4, "m/s"));
    setText("v-solve", fmt(st.solve_time_s === null ? null : 1000 * st.solve_time_s, 3, "ms"));
    setText("v-scaled", fmt(st.scaled_by, 3));
    setText("v-active", (st.active_constraints || []).join(", ") || "none");
  }

  function showEvents(events) {
    const body = $("events").tBodies[0];
    for (const e of events) {
      const tr = document.createElement("tr");
      tr.className = e.level;
      const t = new Date(1000 * e.unix_time_s);
      const cells = [t.toLocaleTimeString([], { hour12: false }) + "." + String(t.getMilliseconds()).padStart(3, "0"),
        e.level, e.source, e.kind, e.message];
      for (const c of cells) { const td = document.createElement("td"); td.textContent = c; tr.appendChild(td); }
      body.insertBefore(tr, body.firstChild);
    }
    while (body.rows.length > MAX_EVENT_ROWS) body.deleteRow(body.rows.length - 1);
  }

  function showCommands(c) {
    S.commands = c;
    $("cmd-buttons").hidden = !c.enabled;
    $("cmd-readonly").hidden = c.enabled;
    setText("cmd-readonly", c.enabled ? "" : "read-only: " + (c.reason || "commands are off"));
  }

  function showLink(link) {
    const peers = (link.peers || []).length + (link.routers || []).length;
    const kind = link.state === "connected" ? "ok" : link.state === "connecting" ? "warn" : "bad";
    setBadge("link-badge", "zenoh: " + link.state + (link.state === "connected" ? " (" + peers + ")" : ""), kind);
    $("link-badge").title = link.error || ("endpoints: " + (link.endpoints || []).join(", "));
    setText("footer-zenoh", "Zenoh " + link.mode + " → " + ((link.endpoints || []).join(", ") || "config file")
      + " · this dashboard's zid: " + (link.zid || "–") + " · queue drops: " + link.dropped);
  }

  function showRobot(r) {
    const age = r.age_s;
    if (r.age_s === null) setBadge("data-badge", "no data", "warn");
    else if (r.stale) setBadge("data-badge", "stale", "bad");
    else setBadge("data-badge", "live", "ok");
    setBadge("alive-badge", r.alive === true ? "online" : r.alive === false ? "offline" : "liveliness: ?",
      r.alive === true ? "ok" : r.alive === false ? "bad" : "neutral");
    setText("age", fmtAge(age));
    setText("rate", r.rate_hz === null ? "–" : r.rate_hz.toFixed(0) + " Hz");
    setText("v-gaps", String(r.seq_gaps));
    setText("v-delay", fmt(r.delay_s === null ? null : 1000 * r.delay_s, 1, "ms"));
    showCommands(r.commands);
    if (r.image && r.image.index !== S.imageIndex) {
      S.imageIndex = r.image.index;
      const img = $("thumb");
      img.src = "/api/image?robot=" + encodeURIComponent(S.robot) + "&i=" + r.image.index;
      img.hidden = false; $("thumb-none").hidden = true;
    }
    setText("image-age", r.image ? "image " + fmtAge(r.image.age_s) + " old" : "");
  }

  // -- the loop --------------------------------------------------------------------------
  async function tick() {
    const t0 = performance.now();
    const gen = S.generation;
    let url = "/api/poll";
    if (S.robot) url += "?robot=" + encodeURIComponent(S.robot) + "&since=" + S.cursor
      + "&events_since=" + S.eventCursor;
    const abort = new AbortController();
    const timer = setTimeout(() => abort.abort(), SERVER_TIMEOUT_MS);
    try {
      const resp = await fetch(url, { signal: abort.signal, cache: "no-store" });
      const data = await resp.json();
      S.lastOkMs = performance.now();
      setBadge("server-badge", "dashboard server: ok", "ok");
      showLink(data.link);
      updateRobotList(data.robots);
      const r = data.robot;
      if (r && gen === S.generation && r.robot === S.robot) {
        if (S.windowS > FAST_WINDOW_S) {
          if (performance.now() - S.lastHistoryMs > HISTORY_REFRESH_MS) loadHistory();
        } else if (S.cursor >= 0 || r.cursor < 0 || !S.historyBusy) {
          if (r.missed) loadHistory(); else appendSamples(r.samples);
          S.cursor = Math.max(S.cursor, r.cursor);
        }
        S.eventCursor = r.event_cursor;
        S.latest = r.state;
        showEvents(r.events);
        showState(r.state);
        showRobot(r);
      } else if (resp.status === 404 && S.robot) {
        selectRobot(null);
      }
      drawPlots();
    } catch (e) {
      stats.failures++;
    } finally {
      clearTimeout(timer);
    }
    if (performance.now() - S.lastOkMs > SERVER_TIMEOUT_MS) {
      setBadge("server-badge", "dashboard server: unreachable", "bad");
      setBadge("data-badge", "stale", "bad");
    }
    stats.polls++;
    stats.lastPollMs = performance.now() - t0;
    S.pollTimes.push(performance.now());
    while (S.pollTimes.length && S.pollTimes[0] < performance.now() - 2000) S.pollTimes.shift();
    stats.rateHz = S.pollTimes.length > 1
      ? (S.pollTimes.length - 1) / ((S.pollTimes[S.pollTimes.length - 1] - S.pollTimes[0]) / 1000) : 0;
    setText("ui-rate", stats.rateHz.toFixed(0) + " Hz");
    setTimeout(tick, Math.max(0, S.pollMs - (performance.now() - t0)));
  }

  // A POST carries this page's token (the server checks it, and the Origin, the browser's).
  function postHeaders() {
    const meta = document.querySelector('meta[name="vscbf-token"]');
    return { "Content-Type": "application/json", "X-Vscbf-Token": meta ? meta.content : "" };
  }

  async function sendCommand(command) {
    if (!S.robot) return;
    setText("cmd-result", "sending " + command + "…");
    try {
      const r = await fetch("/api/command", { method: "POST", headers: postHeaders(),
        body: JSON.stringify({ robot: S.robot, command: command }) });
      const body = await r.json();
      setText("cmd-result", r.ok ? "sent " + command + " to " + S.robot : "not sent: " + (body.error || r.status));
    } catch (e) {
      setText("cmd-result", "not sent: the dashboard server is unreachable");
    }
  }

  async function init() {
    try {
      const cfg = await (await fetch("/api/config")).json();
      S.pollMs = Math.round(1000 * cfg.poll_period_s);
      S.staleAfterS = cfg.stale_after_s;
    } catch (e) { /* defaults */ }
    $("robot-select").addEventListener("change", (e) => selectRobot(e.target.value));
    $("window-select").addEventListener("change", (e) => {
      S.windowS = Number(e.target.value); S.generation++; S.samples = []; S.cursor = -1; loadHistory();
    });
    S.windowS = Number($("window-select").value);
    $("btn-pause").addEventListener("click", () => sendCommand("pause"));
    $("btn-resume").addEventListener("click", () => sendCommand("resume"));
    $("btn-start").addEventListener("click", () => sendCommand("start"));
    $("btn-stop").addEventListener("click", () => sendCommand("stop"));
    $("btn-clear-memory").addEventListener("click", () => sendCommand("clear_memory"));
    $("watch-form").addEventListener("submit", async (e) => {
      e.preventDefault();
      const name = $("watch-name").value.trim();
      if (!name) return;
      const r = await fetch("/api/watch", { method: "POST", headers: postHeaders(),
        body: JSON.stringify({ robot: name }) });
      if (r.ok) { $("watch-name").value = ""; selectRobot(name); }
    });
    window.addEventListener("resize", drawPlots);
    tick();
  }

  init();
})();
