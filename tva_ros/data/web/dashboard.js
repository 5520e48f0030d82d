/* tva_ros web dashboard: live frames from /ws, panels keyed by topic, charts drawn by uPlot.
 *
 * The server sends a "hello" (meta data and everything it has) and then, at most about 30 times
 * a second, a "frame" with what changed: the newest decoded message of each topic, new history
 * rows (one per cycle shown, over run time) and changed bins of the speed map (order amplitudes
 * at the measurement station against speed). Each panel names the topics it listens to (or the
 * derived streams "history", "speedmap", "status"); a render calls the panels whose inputs
 * changed, once per animation frame. A panel for a new topic: registerPanel({topics, update}).
 *
 * Every live number is also in an element with a data-tva attribute naming its quantity; its
 * data-value attribute holds the exact number (the text is rounded for reading).
 */
'use strict';
(() => {
  const LEVELS = ['OK', 'WARN', 'ERROR', 'STALE'];
  const HISTORY_ROWS = 36000;      // as the server keeps (web_state.HISTORY_ROWS)
  const NO_FRAME_S = 2.5;          // the server sends a frame at least every 0.5 s: gone after this
  const RECONNECT_MS = 1000;
  const T = {
    summary: '/tva/summary', amplitude: '/tva/order_amplitude', damper: '/tva/damper', checks: '/tva/checks',
    critical: '/tva/critical_speeds', diagnostics: '/diagnostics', alarm: '/tva/alarm',
    measured: '/tva/measured_order_amplitude', residual: '/tva/order_residual', calibration: '/tva/calibration',
  };
  const COLORS = ['#1f5fbf', '#d9480f', '#2b8a3e', '#8e44ad', '#c2255c', '#0b7285', '#795548', '#495057'];

  const state = {
    meta: null, topics: {}, status: {stale: true}, engineTime: null,
    history: {columns: {t_s: []}}, speedmap: {orders: [], amp: []},
    connection: 'connecting', lastFrameAt: 0,
  };
  // What the page measured: frames received, renders, per rendered cycle the time and the latency
  // from publication (the solver's DDS source timestamp) to the end of the render.
  const stats = {frames: 0, renders: 0, cycleRenderTimes: [], latencyMs: [], hello: 0};
  window.tvaState = state;
  window.tvaStats = stats;

  const panels = [];
  function registerPanel(panel) { panels.push(panel); if (state.meta && panel.init) panel.init(state.meta); }
  window.tvaPanels = panels;
  window.tvaRegisterPanel = registerPanel;

  // ------------------------------------------------------------------ helpers
  const $ = (sel) => document.querySelector(sel);
  const finite = (v) => typeof v === 'number' && Number.isFinite(v);
  const fmt = (v, digits) => (finite(v) ? (digits ? v.toPrecision(digits) : v.toFixed(0)) : '—');

  function setNumber(name, value, digits) {
    for (const el of document.querySelectorAll(`[data-tva="${name}"]`)) {
      if (finite(value)) {
        el.textContent = value.toFixed(digits);
        el.dataset.value = String(value);
      } else {
        el.textContent = '—';
        el.dataset.value = '';
      }
    }
  }
  function setText(name, text, value) {
    for (const el of document.querySelectorAll(`[data-tva="${name}"]`)) {
      el.textContent = text;
      if (value !== undefined) el.dataset.value = String(value);
    }
  }
  function msgOf(topic) { const e = state.topics[topic]; return e ? e.msg : null; }
  function checks() {
    // /tva/checks: name -> {value, warn, error}
    const m = msgOf(T.checks);
    const out = {};
    if (!m || m.axes.length !== 2) return out;
    const q = m.axes[1].names, n = q.length;
    m.axes[0].names.forEach((name, i) => {
      out[name] = {value: m.data[i * n + q.indexOf('value')], warn: m.data[i * n + q.indexOf('warn')],
                   error: m.data[i * n + q.indexOf('error')]};
    });
    return out;
  }
  function station() { return (state.status && state.status.measurement_station) || 'pulley'; }
  function live() { return state.connection === 'live' && !state.status.stale; }
  function mainCriticalSpeeds() {
    const m = msgOf(T.critical);
    if (!m || m.axes.length !== 2 || !state.meta) return [];
    const q = m.axes[1].names, n = q.length, main = state.meta.main_orders;
    const [lo, hi] = state.meta.speed_range_rpm;
    const out = [];
    m.axes[0].names.forEach((label, i) => {
      const order = m.data[i * n + q.indexOf('order')], speed = m.data[i * n + q.indexOf('speed_rpm')];
      if (main.includes(order) && speed >= lo && speed <= hi) out.push({label, order, speed});
    });
    return out;
  }
  function barredRanges() { const a = msgOf(T.alarm); return (a && a.barred_ranges) || []; }

  // uPlot plugins: limit lines (y), bands and markers (x), drawn on the plot's canvas
  function overlays(getLimits, getBands, getMarkers) {
    return {hooks: {
      drawClear: [(u) => {
        const bands = getBands ? getBands() : [];
        if (!bands.length) return;
        const ctx = u.ctx, {left, top, width, height} = u.bbox;
        ctx.save();
        ctx.beginPath(); ctx.rect(left, top, width, height); ctx.clip();
        for (const b of bands) {
          const x0 = u.valToPos(b.lo, 'x', true), x1 = u.valToPos(b.hi, 'x', true);
          ctx.fillStyle = b.color;
          ctx.fillRect(Math.min(x0, x1), top, Math.max(2, Math.abs(x1 - x0)), height);
        }
        ctx.restore();
      }],
      draw: [(u) => {
        const ctx = u.ctx, {left, top, width, height} = u.bbox, dpr = devicePixelRatio || 1;
        ctx.save();
        ctx.beginPath(); ctx.rect(left, top, width, height); ctx.clip();
        ctx.font = `${11 * dpr}px sans-serif`;
        ctx.textAlign = 'left';
        ctx.textBaseline = 'bottom';
        for (const l of (getLimits ? getLimits() : [])) {
          if (!finite(l.value)) continue;
          const y = u.valToPos(l.value, 'y', true);
          ctx.strokeStyle = l.color; ctx.lineWidth = 1.5 * dpr; ctx.setLineDash(l.dash || [6 * dpr, 4 * dpr]);
          ctx.beginPath(); ctx.moveTo(left, y); ctx.lineTo(left + width, y); ctx.stroke();
          ctx.fillStyle = l.color; ctx.fillText(l.label, left + 4 * dpr, y - 3 * dpr);
        }
        for (const m of (getMarkers ? getMarkers() : [])) {
          const x = u.valToPos(m.x, 'x', true);
          ctx.strokeStyle = m.color || '#4a5fc1'; ctx.lineWidth = 1 * dpr; ctx.setLineDash([2 * dpr, 3 * dpr]);
          ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, top + height); ctx.stroke();
          ctx.fillStyle = m.color || '#4a5fc1'; ctx.fillText(m.label, x + 2 * dpr, top + height - 3 * dpr);
        }
        ctx.restore();
      }],
    }};
  }
  function yRangeWith(getLimits) {
    return (u, min, max) => {
      let hi = finite(max) ? max : 0;
      for (const l of getLimits()) if (finite(l.value)) hi = Math.max(hi, l.value);
      return [0, hi > 0 ? hi * 1.08 : 1];
    };
  }
  function plotWidth(el) { return Math.max(300, el.clientWidth - 4); }
  const charts = [];
  window.addEventListener('resize', () => {
    for (const c of charts) if (c.u) c.u.setSize({width: plotWidth(c.el), height: c.height});
  });
  function chart(el, height, make) {
    const c = {el, height, u: null, key: null};
    c.ensure = (key, opts, data) => {
      if (c.u && c.key === key) { c.u.setData(data); return; }
      if (c.u) c.u.destroy();
      c.u = new uPlot(Object.assign({width: plotWidth(el), height, legend: {live: false}}, opts), data, el);
      c.key = key;
    };
    charts.push(c);
    return c;
  }

  // ------------------------------------------------------------------ panels (keyed by topic)
  registerPanel({
    id: 'speed', topics: [T.summary],
    update() {
      const s = msgOf(T.summary);
      if (!s) return;
      setNumber('speed_rpm', s.values.speed_rpm, 0);
      setNumber('engine_time_s', state.engineTime, 1);
    },
  });

  registerPanel({
    id: 'numbers', topics: [T.summary, T.checks, 'status'],
    update() {
      const s = msgOf(T.summary);
      const c = checks();
      setText('measurement_station', station());
      for (const el of document.querySelectorAll('.station')) el.textContent = station();
      if (!s) return;
      const v = s.values;
      setNumber('front_end_torque_Nm', v.front_end_torque_Nm, 0);
      setNumber('rear_end_torque_Nm', v.rear_end_torque_Nm, 0);
      setNumber('damper_power_W', v.damper_power_W, 0);
      setNumber('pulley_amplitude_deg', v.pulley_max_amplitude_deg, 3);
      setNumber('pulley_max_order', v.pulley_max_order, 1);
      const pct = (name, value, check) => {
        const lim = c[check];
        const p = lim && finite(value) && finite(lim.error) && lim.error > 0 ? 100 * value / lim.error : null;
        for (const el of document.querySelectorAll(`[data-tva="${name}"]`)) {
          el.textContent = p === null ? '' : `${p.toFixed(0)} % of limit ${lim.error.toPrecision(4)}`;
          el.dataset.value = p === null ? '' : String(p);
        }
      };
      pct('front_end_torque_pct_of_limit', v.front_end_torque_Nm, 'front_end_torque');
      pct('rear_end_torque_pct_of_limit', v.rear_end_torque_Nm, 'rear_end_torque');
      pct('pulley_amplitude_pct_of_limit', v.pulley_max_amplitude_deg, `order_amplitude[${station()}]`);
    },
  });

  registerPanel({
    id: 'alarm', topics: [T.alarm, 'status'],
    update() {
      const banner = $('#alarm');
      const a = msgOf(T.alarm);
      let level, text;
      if (state.connection !== 'live') {
        level = 3; text = 'no connection to the dashboard server: reconnecting';
      } else if (state.status.stale) {
        const age = state.status.summary_age_s;
        level = 3;
        text = finite(age) ? `no results from the solver for ${age.toFixed(1)} s` : 'waiting for the first solver results';
      } else if (a) {
        level = a.level; text = a.message;
      } else {
        level = 3; text = 'waiting for the monitor (/tva/alarm)';
      }
      banner.dataset.level = String(level);
      setText('alarm_level', LEVELS[level] || String(level), level);
      setText('alarm_message', text);
    },
  });

  registerPanel({
    id: 'speed-axis', topics: [T.alarm, T.critical, T.summary],
    update() {
      if (!state.meta) return;
      const svg = $('#speed-axis-svg');
      const W = svg.clientWidth || 800, pad = 40;
      const [lo, hi] = state.meta.speed_range_rpm;
      const x = (n) => pad + (W - 2 * pad) * (n - lo) / (hi - lo);
      const clamp = (n) => Math.min(hi, Math.max(lo, n));
      const parts = [];
      parts.push(`<line x1="${pad}" y1="30" x2="${W - pad}" y2="30" stroke="#888"/>`);
      for (let n = Math.ceil(lo / 250) * 250; n <= hi; n += 250) {
        parts.push(`<line x1="${x(n)}" y1="27" x2="${x(n)}" y2="33" stroke="#888"/>`,
                   `<text x="${x(n)}" y="46" text-anchor="middle">${n}</text>`);
      }
      parts.push(`<text x="${W - pad + 4}" y="34">r/min</text>`);
      for (const r of barredRanges()) {
        const x0 = x(clamp(r.low_rpm)), x1 = x(clamp(r.high_rpm));
        parts.push(`<rect class="barred" data-tva="barred_range" data-low-rpm="${r.low_rpm}" data-high-rpm="${r.high_rpm}"`
                   + ` x="${x0}" y="20" width="${Math.max(2, x1 - x0)}" height="20"><title>barred ${r.low_rpm}-${r.high_rpm}`
                   + ` r/min: ${r.description.replace(/</g, '&lt;')}</title></rect>`,
                   `<text x="${(x0 + x1) / 2}" y="16" text-anchor="middle" fill="#c62828">barred ${r.low_rpm}-${r.high_rpm}</text>`);
      }
      let lastLabelX = -Infinity, row = 0;
      for (const c of mainCriticalSpeeds().sort((a, b) => a.speed - b.speed)) {
        const cx = x(c.speed);
        row = cx - lastLabelX < 34 ? 1 - row : 0;       // close labels alternate between two rows
        lastLabelX = cx;
        parts.push(`<line class="critical" data-tva="critical_speed" data-rpm="${c.speed}" data-label="${c.label}"`
                   + ` x1="${cx}" y1="24" x2="${cx}" y2="36"/>`,
                   `<text class="critical-label" x="${cx}" y="${row ? 69 : 58}" text-anchor="middle">${c.label}</text>`);
      }
      const s = msgOf(T.summary);
      if (s && finite(s.values.speed_rpm)) {
        const n = clamp(s.values.speed_rpm);
        parts.push(`<path class="now" d="M ${x(n)} 30 l -6 -12 h 12 z"><title>${s.values.speed_rpm.toFixed(0)} r/min</title></path>`);
      }
      svg.innerHTML = parts.join('');
    },
  });

  const ordersChart = chart($('#plot-orders'), 240);
  registerPanel({
    id: 'orders', topics: [T.amplitude, T.checks, 'status'],
    update() {
      const m = msgOf(T.amplitude);
      if (!m || m.axes.length !== 2) return;
      const stations = m.axes[1].names, j = stations.indexOf(station());
      if (j < 0) return;
      const orders = m.axes[0].names.map(Number), n = stations.length;
      const amp = orders.map((_, i) => m.data[i * n + j]);
      const lim = checks()[`order_amplitude[${station()}]`];
      const limits = () => (lim ? [{value: lim.warn, color: '#d99a00', label: `warn ${lim.warn} deg`},
                                    {value: lim.error, color: '#c62828', label: `limit ${lim.error} deg`}] : []);
      ordersChart.limits = limits;
      ordersChart.ensure('orders', {
        scales: {x: {time: false, range: [0, 12.5]}, y: {range: yRangeWith(() => ordersChart.limits())}},
        axes: [{label: 'order'}, {label: 'deg'}],
        series: [{label: 'order'}, {label: `amplitude at ${station()}`, stroke: COLORS[0], fill: 'rgba(31,95,191,0.55)',
                                    paths: uPlot.paths.bars({size: [0.7, 40]}), points: {show: false}}],
        plugins: [overlays(() => ordersChart.limits())],
      }, [orders, amp]);
    },
  });

  const fig20Chart = chart($('#plot-fig20'), 240);
  registerPanel({
    id: 'fig20', topics: ['speedmap', T.critical, T.alarm, T.checks],
    update() {
      const sm = state.speedmap;
      if (!state.meta || !sm.orders.length) return;
      const grid = state.meta.speed_grid_rpm;
      const main = state.meta.main_orders.filter((k) => sm.orders.includes(k));
      const lim = checks()[`order_amplitude[${station()}]`];
      fig20Chart.limits = () => (lim ? [{value: lim.error, color: '#c62828', label: `limit ${lim.error} deg`}] : []);
      const data = [grid].concat(main.map((k) => sm.amp[sm.orders.indexOf(k)]));
      fig20Chart.ensure(`fig20:${main.join(',')}`, {
        scales: {x: {time: false, range: state.meta.speed_range_rpm}, y: {range: yRangeWith(() => fig20Chart.limits())}},
        axes: [{label: 'speed (r/min)'}, {label: `deg at ${station()}`}],
        series: [{label: 'r/min'}].concat(main.map((k, i) => ({label: `order ${k}`, stroke: COLORS[i % COLORS.length],
                                                              width: 2, points: {show: false}}))),
        plugins: [overlays(() => fig20Chart.limits(),
                           () => barredRanges().map((r) => ({lo: r.low_rpm, hi: r.high_rpm, color: 'rgba(198,40,40,0.15)'})),
                           () => mainCriticalSpeeds().map((c) => ({x: c.speed, label: c.label})))],
      }, data);
    },
  });

  const torqueChart = chart($('#plot-torque'), 240);
  registerPanel({
    id: 'torque', topics: ['history', T.checks],
    update() {
      const h = state.history.columns;
      if (!h.t_s.length || !h.front_end_torque_Nm) return;
      const c = checks();
      torqueChart.limits = () => {
        const out = [];
        if (c.front_end_torque) out.push({value: c.front_end_torque.error, color: COLORS[0], label: `front-end limit ${c.front_end_torque.error} Nm`});
        if (c.rear_end_torque) out.push({value: c.rear_end_torque.error, color: COLORS[1], label: `rear-end limit ${c.rear_end_torque.error} Nm`});
        return out;
      };
      torqueChart.ensure('torque', {
        scales: {x: {time: false}, y: {range: yRangeWith(() => torqueChart.limits())}},
        axes: [{label: 'engine time (s)'}, {label: 'Nm'}],
        series: [{label: 's'}, {label: 'front end', stroke: COLORS[0], width: 1.5, points: {show: false}},
                 {label: 'rear end', stroke: COLORS[1], width: 1.5, points: {show: false}}],
        plugins: [overlays(() => torqueChart.limits())],
      }, [h.t_s, h.front_end_torque_Nm, h.rear_end_torque_Nm]);
    },
  });

  const damperChart = chart($('#plot-damper'), 240);
  registerPanel({
    id: 'damper', topics: ['history'],
    update() {
      const h = state.history.columns;
      const elements = Object.keys(h).filter((k) => k.startsWith('power_W[')).map((k) => k.slice(8, -1));
      if (!h.t_s.length) return;
      const series = [{label: 's'}], data = [h.t_s];
      if (elements.length) {
        elements.forEach((e, i) => {
          series.push({label: `${e}`, stroke: COLORS[i % COLORS.length], width: 1.5, points: {show: false}});
          data.push(h[`power_W[${e}]`]);
        });
        elements.forEach((e, i) => {
          series.push({label: `${e} permissible`, stroke: COLORS[i % COLORS.length], dash: [6, 4], width: 1.2,
                       points: {show: false}});
          data.push(h[`permissible_W[${e}]`] || h.t_s.map(() => null));
        });
      } else if (h.damper_power_W) {
        series.push({label: 'damper (none)', stroke: COLORS[0], width: 1.5, points: {show: false}});
        data.push(h.damper_power_W);
      } else {
        return;
      }
      damperChart.ensure(`damper:${elements.join(',')}`, {
        scales: {x: {time: false}, y: {range: (u, min, max) => [0, finite(max) && max > 0 ? max * 1.08 : 1]}},
        axes: [{label: 'engine time (s)'}, {label: 'W'}], series,
      }, data);
    },
  });

  registerPanel({
    id: 'diagnostics', topics: [T.diagnostics, 'status'],
    update() {
      const m = msgOf(T.diagnostics);
      const body = $('#diagnostics tbody');
      if (!m) return;
      const now = state.status.server_wall || Date.now() / 1000;
      const rows = m.status.map((st) => {
        const old = finite(st.recv_wall) && now - st.recv_wall > 5.0;    // as viewers: STALE after 5 s
        const values = Object.entries(st.values).map(([k, v]) => `${k}=${v}`).join(', ');
        const tr = document.createElement('tr');
        tr.dataset.tva = 'diagnostic';
        tr.dataset.name = st.name;
        tr.dataset.level = String(st.level);
        if (old) tr.className = 'old';
        for (const [cls, text] of [['level', old ? 'STALE' : (LEVELS[st.level] || st.level)], ['name', st.name],
                                   ['message', st.message], ['values', values]]) {
          const td = document.createElement('td');
          td.className = cls;
          td.textContent = text;
          tr.appendChild(td);
        }
        return tr;
      });
      body.replaceChildren(...rows);
    },
  });

  // the measured channel: main orders measured against the model at the first encoder's station,
  // the latched calibration estimate and the monitor's damper health
  registerPanel({
    id: 'measured', topics: [T.measured, T.residual, T.calibration, T.diagnostics],
    update() {
      const m = msgOf(T.measured), r = msgOf(T.residual), c = msgOf(T.calibration), d = msgOf(T.diagnostics);
      const body = $('#measured tbody');
      if (m && r && m.axes.length === 2 && r.axes.length === 3) {
        const orders = m.axes[0].names, stations = m.axes[1].names, ns = stations.length;
        const si = Math.max(0, stations.indexOf(station()));
        setText('measured_station', stations[si] || '');
        const rows = [];
        orders.forEach((name, k) => {
          if (!(state.meta && state.meta.main_orders || []).includes(Number(name))) return;
          const meas = m.data[k * ns + si], model = r.data[(k * ns + si) * 4];
          const tr = document.createElement('tr');
          for (const v of [`${name}`, fmt(meas, 4), fmt(model, 4), finite(meas) && finite(model) ? fmt(meas - model, 4) : '—']) {
            const td = document.createElement('td'); td.textContent = v; tr.appendChild(td);
          }
          rows.push(tr);
        });
        body.replaceChildren(...rows);
      }
      if (c && c.axes.length === 2) {
        const names = c.axes[0].names, q = c.axes[1].names, nq = q.length;
        const at = (i, key) => c.data[i * nq + q.indexOf(key)];
        const text = names.map((n, i) => `${n} = ${fmt(at(i, 'value'), 4)} ± ${fmt(at(i, 'std'), 2)} `
          + `(configured ${fmt(at(i, 'configured'), 4)})`).join('; ');
        setText('calibration', names.length ? `${text}; ${fmt(at(0, 'cycles_used'), 0)} speed bins used` : 'no parameter');
      }
      const h = d && d.status.find((st) => st.name === 'tva_monitor: damper_health');
      if (h) setText('damper_health', `${LEVELS[h.level] || h.level}: ${h.message}`, h.level);
    },
  });

  registerPanel({
    id: 'connection', topics: ['status'],
    update() {
      const st = state.connection !== 'live' ? state.connection : (state.status.stale ? 'stale' : 'live');
      for (const el of document.querySelectorAll('[data-tva="connection"]')) {
        el.dataset.state = st;
        el.textContent = st.toUpperCase();
      }
    },
  });

  // ------------------------------------------------------------------ frames
  let dirty = new Set();
  let scheduled = false;

  function markDirty(key) {
    dirty.add(key);
    if (!scheduled) { scheduled = true; requestAnimationFrame(render); }
  }

  function render() {
    scheduled = false;
    const changed = dirty;
    dirty = new Set();
    for (const p of panels) {
      if (p.topics.some((t) => changed.has(t))) {
        try { p.update(changed); } catch (err) { console.error(`panel ${p.id}:`, err); }
      }
    }
    stats.renders += 1;
    const s = state.topics[T.summary];
    if (changed.has(T.summary) && s) {
      const now = performance.timeOrigin + performance.now();
      stats.cycleRenderTimes.push(now);
      if (s.pub_wall > 0) stats.latencyMs.push(now - s.pub_wall * 1000);
      for (const a of [stats.cycleRenderTimes, stats.latencyMs]) if (a.length > 4000) a.splice(0, 2000);
      showRate(now);
    }
  }

  function showRate(now) {
    const t = stats.cycleRenderTimes;
    let i = t.length - 1;
    while (i > 0 && now - t[i - 1] <= 2000) i -= 1;
    const n = t.length - i;
    const rate = n > 1 ? (n - 1) / ((t[t.length - 1] - t[i]) / 1000) : null;
    setNumber('page_update_rate_hz', rate, 1);
    const lat = stats.latencyMs.slice(-50).sort((a, b) => a - b);
    setNumber('page_latency_ms', lat.length ? lat[Math.floor(lat.length / 2)] : null, 0);
  }

  function reset(meta) {
    state.meta = meta;
    state.topics = {};
    state.history = {columns: {t_s: []}};
    state.speedmap = {orders: [], amp: []};
    for (const p of panels) if (p.init) p.init(meta);
  }

  function mergeHistory(h) {
    const cols = state.history.columns;
    const n = cols.t_s.length;
    for (const name of Object.keys(h.columns)) {
      if (!cols[name]) cols[name] = new Array(n).fill(null);
    }
    const added = h.columns.t_s.length;
    for (const [name, col] of Object.entries(cols)) {
      const src = h.columns[name];
      if (src) { for (const v of src) col.push(v); } else { for (let i = 0; i < added; i++) col.push(null); }
    }
    if (cols.t_s.length > HISTORY_ROWS) {
      const drop = Math.floor(cols.t_s.length / 2);
      for (const col of Object.values(cols)) col.splice(0, drop);
    }
  }

  function mergeSpeedmap(sm) {
    const grid = state.meta.speed_grid_rpm;
    const cur = state.speedmap;
    if (cur.orders.join() !== sm.orders.join()) {
      cur.orders = sm.orders.slice();
      cur.amp = sm.orders.map(() => new Array(grid.length).fill(null));
    }
    sm.bins.forEach((bin, b) => { sm.amplitude_deg[b].forEach((v, k) => { cur.amp[k][bin] = v; }); });
  }

  function onFrame(frame) {
    stats.frames += 1;
    state.lastFrameAt = Date.now();
    if (frame.type === 'hello') { stats.hello += 1; reset(frame.meta); for (const p of panels) p.topics.forEach(markDirty); }
    if (state.connection !== 'live') state.connection = 'live';
    state.status = Object.assign({}, frame.status, {server_wall: frame.server_wall});
    markDirty('status');
    if (frame.engine_time_s !== undefined) state.engineTime = frame.engine_time_s;
    for (const [name, entry] of Object.entries(frame.topics || {})) {
      state.topics[name] = entry;
      markDirty(name);
    }
    if (frame.history) { mergeHistory(frame.history); markDirty('history'); }
    if (frame.speedmap) { mergeSpeedmap(frame.speedmap); markDirty('speedmap'); }
  }

  let ws = null;
  function connect() {
    const url = `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws`;
    ws = new WebSocket(url);
    ws.onmessage = (ev) => {
      try { onFrame(JSON.parse(ev.data)); } catch (err) { console.error('bad frame', err); }
    };
    ws.onclose = () => {
      ws = null;
      state.connection = 'disconnected';
      markDirty('status');
      setTimeout(connect, RECONNECT_MS);
    };
    ws.onerror = () => { if (ws) ws.close(); };
  }
  setInterval(() => {
    if (state.connection === 'live' && Date.now() - state.lastFrameAt > NO_FRAME_S * 1000) {
      state.connection = 'disconnected';
      markDirty('status');
      if (ws) ws.close();
    }
  }, 500);
  connect();
})();
