// weave-ag operator display: the service's own API and event stream, hand-written canvas code
// (no library, no build step; see crates/ag-service/web/README.md for why).
'use strict';

const $ = (id) => document.getElementById(id);
// Script errors kept for whoever looks (and the tests, in either browser).
const pageErrors = [];
window.addEventListener('error', (e) => pageErrors.push(String(e.message || e)));
window.addEventListener('unhandledrejection', (e) => pageErrors.push('unhandled: ' + String(e.reason)));
// Everything the page knows, for the operator and for the browser tests (window.agDisplay).
const S = (window.agDisplay = {
  status: null, state: 'unknown', settling: null, lastSeq: 0, connected: false,
  authRequired: false, rows: [], corrections: [], alerts: [], detail: null, row: null,
  image: null, header: {}, view: null, painted: [], overlays: {}, chartLast: {}, focus: null,
  lastFrameWall: null, reconnects: 0, errors: pageErrors,
});

// ---------- API ----------
// Every request has a time limit: a connection kept from before an outage can hang forever.
function get(path, ms = 5000) {
  const c = new AbortController(), t = setTimeout(() => c.abort(), ms);
  return fetch(path, { signal: c.signal }).finally(() => clearTimeout(t));
}
function token() { return $('token').value.trim(); }
async function api(method, path, body) {
  const headers = { 'Content-Type': 'application/json' };
  if (token()) headers.Authorization = 'Bearer ' + token();
  const c = new AbortController(), t = setTimeout(() => c.abort(), 10000);
  const r = await fetch('/api/v1/' + path, { method, headers, signal: c.signal, body: body === undefined ? undefined : JSON.stringify(body) }).finally(() => clearTimeout(t));
  let j = null;
  try { j = await r.json(); } catch (e) { j = { error: 'not JSON' }; }
  return { code: r.status, body: j };
}

const SAMPLE = {
  'ob-lifu': { mode: 'lifu', ob_id: 1001, field: { ra_deg: 165, dec_deg: 35, sky_pa_deg: 40 }, exposures: 1, exposure_s: 3600, readout_s: 0 },
  'ob-mos': { mode: 'mos', ob_id: 1002, field: { ra_deg: 165, dec_deg: 35, sky_pa_deg: 10 }, fibres: 'auto', seeing_arcsec: 0.8, exposures: 1, exposure_s: 3600, readout_s: 0 },
};

async function command(cmd) {
  let r;
  if (cmd.startsWith('ob-')) r = await api('POST', 'ob', SAMPLE[cmd]);
  else if (cmd === 'dither') r = await api('POST', 'dither', { dx_arcsec: 3, dy_arcsec: 0 });
  else r = await api('POST', cmd, {});
  $('reply').textContent = `${cmd}: ${r.code} ${r.body.error ? r.body.error : JSON.stringify(r.body)}`;
  refreshStatus();
}

// Which commands each state allows (the service refuses the rest with 409 anyway).
const ALLOWED = {
  idle: ['ob-lifu', 'ob-mos', 'acquire'], done: ['ob-lifu', 'ob-mos'], failed: ['ob-lifu', 'ob-mos'],
  aborted: ['ob-lifu', 'ob-mos'], preparing: ['pause', 'abort'], acquiring: ['pause', 'guide/stop', 'abort'],
  acquired: ['guide/start', 'guide/stop', 'abort'], guiding: ['pause', 'dither', 'guide/stop', 'abort'],
  paused: ['resume', 'guide/stop', 'abort'], dithering: ['abort'], focusing: [], calibrating: [],
};
function updateControls() {
  const readOnly = S.authRequired && !token();
  const ok = ALLOWED[S.state] || [];
  const loaded = S.status && S.status.ob_id != null && S.state === 'idle';
  for (const b of document.querySelectorAll('#controls button')) {
    const c = b.dataset.cmd;
    let on = ok.includes(c) && S.connected && !readOnly;
    if (c === 'acquire') on = on && loaded;
    if (c.startsWith('ob-') && S.state === 'idle') on = on && !loaded;
    b.disabled = !on;
  }
  $('authnote').textContent = S.authRequired ? (token() ? '' : 'read-only') : 'no token needed';
}

// ---------- status, banner, health ----------
async function refreshStatus() {
  try {
    const r = await get('/api/v1/status');
    S.status = await r.json();
    S.authRequired = !!S.status.auth_required;
    setState(S.status.state);
    $('ob').textContent = S.status.ob_id == null ? 'no OB' : 'OB ' + S.status.ob_id;
    $('mode').textContent = S.status.ob_id == null ? '' : S.status.mode;
    health();
    updateControls();
    return true;
  } catch (e) {
    // A connection the browser kept from before an outage can fail once: try again shortly.
    updateControls();
    return false;
  }
}
setInterval(() => { if (S.connected) refreshStatus(); }, 5000);
function setState(s) {
  S.state = s;
  let shown = s;
  if (s === 'guiding' && S.settling) shown = 'settling';
  if (s === 'guiding' && S.row && S.row.status === 'lost') shown = 'lost';
  if (!S.connected) shown = 'disconnected';
  $('state').textContent = shown;
  $('banner').dataset.state = shown;
  $('settling').textContent = s === 'guiding' && S.settling ? S.settling : '';
  updateControls();
}
function dot(id, cls) { const d = $(id); d.classList.remove('ok', 'warn', 'bad'); if (cls) d.classList.add(cls); }
function health() {
  const age = S.lastFrameWall == null ? null : (Date.now() / 1000 - S.lastFrameWall);
  $('age').textContent = age == null ? '-' : age.toFixed(0) + ' s';
  const active = ['acquiring', 'guiding', 'paused', 'dithering', 'acquired'].includes(S.state);
  dot('h-camera', age == null ? null : (active && age > 60 ? 'bad' : active && age > 25 ? 'warn' : 'ok'));
  const o = S.status && S.status.observatory;
  dot('h-tcs', o && o.tcs_state ? 'ok' : 'warn');
  dot('h-board', S.boardLost ? 'bad' : 'ok');
  dot('h-link', S.connected ? 'ok' : 'bad');
}
setInterval(health, 1000);

function alert(kind, text) {
  S.alerts.push({ kind, text });
  const li = document.createElement('li');
  li.className = kind;
  li.textContent = text;
  $('alerts').prepend(li);
  while ($('alerts').children.length > 200) $('alerts').lastChild.remove();
}

// ---------- the event stream ----------
let ws = null;
function connect() {
  ws = new WebSocket(`${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/api/v1/events?since=${S.lastSeq}`);
  ws.onopen = async () => {
    S.connected = true;
    for (let k = 0; k < 10 && !(await refreshStatus()); k++) await new Promise((r) => setTimeout(r, 300));
  };
  ws.onmessage = (m) => { const e = JSON.parse(m.data); if (e.seq) S.lastSeq = e.seq; onEvent(e); };
  ws.onclose = () => {
    if (S.connected) alert('error', 'event stream lost: reconnecting');
    S.connected = false; S.reconnects++; setState(S.state); health();
    setTimeout(connect, 1000);
  };
}

function onEvent(e) {
  switch (e.kind) {
    case 'state_changed':
      if (e.to === 'acquiring' && e.from === 'preparing') { S.rows = []; S.corrections = []; clearAcq(); }
      setState(e.to); break;
    case 'ob_loaded':
      // A new OB: nothing of the last one stays on screen.
      S.rows = []; S.corrections = []; clearAcq(); S.detail = null; S.image = null; S.row = null; S.frameShown = null;
      S.lastFrameWall = null; draw(); drawCharts(); refreshStatus(); break;
    case 'frame': onFrame(e); break;
    case 'correction': S.corrections.push({ t: S.row ? tOf(S.row) : 0, dx: e.dx_arcsec, dy: e.dy_arcsec, drot: e.drot_deg * 1e3 }); break;
    case 'settle_begin': S.settling = 'settling'; setState(S.state); break;
    case 'settling': S.settling = `error ${e.distance_arcsec.toFixed(2)}", below ${e.limit_arcsec}" for ${e.settled_s.toFixed(0)} s`; setState(S.state); break;
    case 'settle_done':
      S.settling = null; setState(S.state);
      if (e.status !== 0) alert('warning', 'not settled: ' + e.error); break;
    case 'warning': alert('warning', e.message); break;
    case 'star_lost': alert('warning', `guide star lost at frame ${e.frame}`); break;
    case 'star_found': alert('info', `guide star found again at frame ${e.frame} (${e.frames_lost} frames lost)`); break;
    case 'noticeboard_lost': S.boardLost = true; alert('error', e.message); break;
    case 'noticeboard_back': S.boardLost = false; alert('info', 'noticeboard back'); break;
    case 'ob_failed': alert('error', 'OB failed: ' + e.error); refreshStatus(); break;
    case 'ob_finished': alert('info', 'OB ended: ' + e.outcome.state + (e.outcome.guiding && e.outcome.guiding.failure ? ' (' + e.outcome.guiding.failure + ')' : '')); refreshStatus(); break;
    case 'command_refused': alert('warning', `${e.command} refused: ${e.reason}`); break;
    case 'operation_result': if (e.result && e.result.positions_mm) { S.focus = e.result; drawFocus(); } break;
    default: break;
  }
}

function tOf(row) { return Date.parse(row.time_utc) / 1000; }

function onFrame(e) {
  const row = e.row;
  S.row = row; S.detail = e.detail || null;
  S.lastFrameWall = e.wall_time;
  S.rows.push(row);
  if (S.rows.length > 20000) S.rows.shift();
  if (row.phase === 'acquisition') addAcq(row);
  setState(S.state);
  drawCharts();
  fetchFrame(e.seq, e.wall_time);
}

// ---------- acquisition history ----------
function clearAcq() { $('acq').tBodies[0].innerHTML = ''; }
function addAcq(r) {
  const tr = document.createElement('tr');
  const f = (v, d) => (v == null || Number.isNaN(v) ? '-' : Number(v).toFixed(d));
  for (const v of [r.frame, f(r.dx_arcsec, 2), f(r.dy_arcsec, 2), f(r.drot_mdeg, 1), r.status]) {
    const td = document.createElement('td'); td.textContent = v; tr.appendChild(td);
  }
  $('acq').tBodies[0].appendChild(tr);
}

// ---------- the frame: FITS in, stretched on the page ----------
let fetching = false, wanted = null;
async function fetchFrame(seq, wall) {
  wanted = { seq, wall };
  if (fetching) return;
  fetching = true;
  try {
    while (wanted) {
      const w = wanted; wanted = null;
      let r;
      try { r = await get('/api/v1/frame.fits', 10000); } catch (e) { continue; }
      if (!r.ok) continue;
      const img = parseFits(await r.arrayBuffer());
      S.image = img; S.header = img.header;
      renderImage();
      requestAnimationFrame(() => {
        // Painted: from the event's stamp to the frame on screen.
        S.painted.push({ seq: w.seq, ms: Date.now() - w.wall * 1000 });
        if (S.painted.length > 1000) S.painted.shift();
      });
    }
  } finally { fetching = false; }
}

function parseFits(buf) {
  const b = new Uint8Array(buf);
  const header = {};
  let off = 0;
  for (; off + 80 <= b.length; off += 80) {
    const card = String.fromCharCode.apply(null, b.subarray(off, off + 80));
    const key = card.slice(0, 8).trim();
    if (key === 'END') { off += 80; break; }
    if (card[8] !== '=') continue;
    let v = card.slice(10).trim();
    if (v[0] === "'") {
      let s = '', i = 1;
      for (; i < v.length; i++) { if (v[i] === "'") { if (v[i + 1] === "'") { s += "'"; i++; } else break; } else s += v[i]; }
      header[key] = s.trimEnd();
    } else {
      v = v.split('/')[0].trim();
      header[key] = v === 'T' ? true : v === 'F' ? false : Number(v);
    }
  }
  off = Math.ceil(off / 2880) * 2880;
  const nx = header.NAXIS1, ny = header.NAXIS2, bitpix = header.BITPIX;
  const dv = new DataView(buf, off);
  const n = nx * ny, data = new Float32Array(n);
  const bs = header.BSCALE ?? 1, bz = header.BZERO ?? 0;
  if (bitpix === -32) for (let i = 0; i < n; i++) data[i] = dv.getFloat32(i * 4, false);
  else if (bitpix === 16) for (let i = 0; i < n; i++) data[i] = dv.getInt16(i * 2, false) * bs + bz;
  else if (bitpix === -64) for (let i = 0; i < n; i++) data[i] = dv.getFloat64(i * 8, false);
  else if (bitpix === 32) for (let i = 0; i < n; i++) data[i] = dv.getInt32(i * 4, false) * bs + bz;
  return { nx, ny, data, header };
}

function sample(data) {
  const step = Math.max(1, Math.floor(data.length / 20000)), s = [];
  for (let i = 0; i < data.length; i += step) if (Number.isFinite(data[i])) s.push(data[i]);
  s.sort((a, b) => a - b);
  return s;
}
// The stretch: lo, hi and the transfer function, from a sorted sample.
function stretch(s) {
  const c = Number($('contrast').value), kind = $('stretch').value;
  const q = (f) => s[Math.min(s.length - 1, Math.max(0, Math.round((s.length - 1) * f)))];
  if (kind === 'linear') { const lo = q(0.005), hi = q(0.995); return { lo, hi, f: (t) => t }; }
  if (kind === 'zscale') {
    // IRAF's zscale, simplified: the slope of the sorted sample's middle half, divided by the
    // contrast, about the median.
    const n = s.length, i0 = Math.floor(n / 4), i1 = Math.floor(3 * n / 4);
    const slope = (s[i1] - s[i0]) / Math.max(1, i1 - i0);
    const zc = c / 100, m = q(0.5);
    const lo = Math.max(s[0], m - (slope / zc) * n / 2), hi = Math.min(s[n - 1], m + (slope / zc) * n / 2);
    return { lo, hi, f: (t) => t };
  }
  // asinh from one noise sigma below the median (the sky stays dark grey) to the 99.9th
  // percentile; the contrast sets how much the faint end is lifted.
  const sigma = (q(0.84) - q(0.16)) / 2, lo = q(0.5) - sigma, hi = Math.max(q(0.999), lo + 60 * sigma), a = c / 3;
  return { lo, hi, f: (t) => Math.asinh(t * a) / Math.asinh(a) };
}

// The MOS remapped image (paper section 3.1): each fibre's patch of the CCD side by side, in
// fibre order, the gaps at the frame's median. Returns the image shown and the map from CCD
// pixels to it.
function remap(img, fibres) {
  const T = Math.ceil(2.2 * Math.max(...fibres.map((f) => f.diameter_px))), cols = Math.min(4, fibres.length);
  const rows = Math.ceil(fibres.length / cols), nx = cols * T, ny = rows * T;
  const q = sample(img.data), med = q.length ? q[q.length >> 1] : 0;
  const data = new Float32Array(nx * ny).fill(med), tiles = [];
  fibres.forEach((f, k) => {
    const ox = (k % cols) * T, oy = (rows - 1 - Math.floor(k / cols)) * T; // first row at the top
    const x0 = Math.round(f.ccd_x_px) - (T >> 1), y0 = Math.round(f.ccd_y_px) - (T >> 1);
    for (let y = 0; y < T; y++) for (let x = 0; x < T; x++) {
      const sx = x0 + x, sy = y0 + y;
      if (sx >= 0 && sy >= 0 && sx < img.nx && sy < img.ny) data[(oy + y) * nx + ox + x] = img.data[sy * img.nx + sx];
    }
    tiles.push({ id: f.fibre_id, ox, oy, x0, y0 });
  });
  const map = (x, y, id) => {
    const t = tiles.find((t) => t.id === id) || tiles[0];
    return [x - t.x0 + t.ox, y - t.y0 + t.oy];
  };
  return { nx, ny, data, map, tiles, T };
}
function remapOn() { const e = $('remap'); return e && e.checked && S.detail && S.detail.fibres && S.detail.fibres.length > 0; }

let offscreen = null;
function renderImage() {
  if (!S.image) return;
  S.shown = remapOn() ? remap(S.image, S.detail.fibres) : { nx: S.image.nx, ny: S.image.ny, data: S.image.data, map: (x, y) => [x, y] };
  const img = S.shown;
  const st = stretch(sample(img.data));
  const { nx, ny, data } = img;
  offscreen = offscreen && offscreen.width === nx && offscreen.height === ny ? offscreen : Object.assign(document.createElement('canvas'), { width: nx, height: ny });
  const ctx = offscreen.getContext('2d'), id = ctx.createImageData(nx, ny), px = id.data;
  const span = st.hi - st.lo || 1;
  for (let y = 0; y < ny; y++) {
    const row = (ny - 1 - y) * nx; // FITS rows run bottom to top
    for (let x = 0; x < nx; x++) {
      const v = data[y * nx + x];
      const t = Number.isFinite(v) ? Math.min(1, Math.max(0, st.f((v - st.lo) / span))) : 0;
      const g = (t * 255) | 0, k = (row + x) * 4;
      px[k] = g; px[k + 1] = g; px[k + 2] = g; px[k + 3] = 255;
    }
  }
  ctx.putImageData(id, 0, 0);
  S.stretch = { kind: $('stretch').value, lo: st.lo, hi: st.hi };
  S.frameShown = S.row ? S.row.frame : null;
  if (S.firstFrameMs == null) S.firstFrameMs = performance.now();
  if (!S.view || S.view.nx !== nx || S.view.ny !== ny) fit();
  $('remaplabel').hidden = !(S.detail && S.detail.fibres && S.detail.fibres.length);
  draw();
}

function fit() {
  const c = $('frame'), img = S.shown || S.image;
  if (!img) return;
  sizeCanvas(c);
  const scale = Math.min(c.width / img.nx, c.height / img.ny);
  S.view = { nx: img.nx, ny: img.ny, scale, ox: (c.width - img.nx * scale) / 2, oy: (c.height - img.ny * scale) / 2 };
}
function sizeCanvas(c) {
  const r = window.devicePixelRatio || 1;
  const w = Math.max(100, Math.round(c.clientWidth * r)), h = Math.max(100, Math.round(c.clientHeight * r));
  if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
}
// Image pixel (0-based, y up) to canvas, and back.
function toCanvas(x, y) { const v = S.view; return [v.ox + (x + 0.5) * v.scale, v.oy + (v.ny - 0.5 - y) * v.scale]; }
function toPixel(cx, cy) { const v = S.view; return [(cx - v.ox) / v.scale - 0.5, v.ny - 0.5 - (cy - v.oy) / v.scale]; }

function overlayOn(name) { const el = document.querySelector(`[data-overlay="${name}"]`); return el && el.checked; }

function draw() {
  const c = $('frame'), ctx = c.getContext('2d');
  sizeCanvas(c);
  ctx.fillStyle = '#000'; ctx.fillRect(0, 0, c.width, c.height);
  if (!S.image || !S.view) { drawFibres(); drawProfile(); return; }
  const v = S.view;
  ctx.imageSmoothingEnabled = v.scale < 1;
  ctx.drawImage(offscreen, v.ox, v.oy, v.nx * v.scale, v.ny * v.scale);
  drawOverlays(ctx);
  drawFibres();
  drawProfile();
}

function drawOverlays(ctx) {
  const d = S.detail, o = (S.overlays = { frame: d ? d.frame : null, matched: [], expected: [], guide: null, guidePixel: null, fibres: [], compass: null });
  const r = Math.max(6, 4 * (S.view.scale || 1));
  const vs = Number($('vscale').textContent);
  ctx.lineWidth = Math.max(1, (window.devicePixelRatio || 1));
  if (d && d.detected && overlayOn('detected')) {
    ctx.strokeStyle = '#d2a8ff';
    for (const [x, y] of d.detected) { const [cx, cy] = toCanvas(x, y); ctx.strokeRect(cx - r * 0.7, cy - r * 0.7, 1.4 * r, 1.4 * r); }
    o.detected = d.detected.length;
  }
  if (d && d.stars) {
    for (const s of d.stars) {
      const [ex, ey] = toCanvas(s.expected_x_px, s.expected_y_px);
      if (overlayOn('expected')) { ctx.strokeStyle = '#ff9f43'; cross(ctx, ex, ey, r); o.expected.push([s.expected_x_px, s.expected_y_px]); }
      if (s.x_px == null) continue;
      const [mx, my] = toCanvas(s.x_px, s.y_px);
      if (overlayOn('matched')) { ctx.strokeStyle = '#3fb950'; circle(ctx, mx, my, r); o.matched.push([s.x_px, s.y_px]); }
      if (overlayOn('pairs')) { ctx.strokeStyle = 'rgba(255,255,255,0.5)'; line(ctx, ex, ey, mx, my); }
      if (overlayOn('vectors')) {
        const [vx, vy] = toCanvas(s.expected_x_px + (s.x_px - s.expected_x_px) * vs, s.expected_y_px + (s.y_px - s.expected_y_px) * vs);
        ctx.strokeStyle = '#f85149'; line(ctx, ex, ey, vx, vy);
      }
    }
  }
  if (d && d.guide && overlayOn('guide')) {
    const g = d.guide;
    const [gx, gy] = toCanvas(g.guide_x_px, g.guide_y_px);
    ctx.strokeStyle = '#58a6ff'; cross(ctx, gx, gy, 2.5 * r); o.guidePixel = [g.guide_x_px, g.guide_y_px];
    if (g.x_px != null) { const [sx, sy] = toCanvas(g.x_px, g.y_px); circle(ctx, sx, sy, 2 * r); o.guide = [g.x_px, g.y_px]; }
  }
  if (d && d.fibres && overlayOn('outline')) {
    const m = S.shown.map;
    for (const f of d.fibres) {
      const [cx, cy] = toCanvas(...m(f.ccd_x_px, f.ccd_y_px, f.fibre_id));
      if (f.x_px != null && overlayOn('matched')) {
        const [mx, my] = toCanvas(...m(f.x_px, f.y_px, f.fibre_id));
        ctx.strokeStyle = '#3fb950'; circle(ctx, mx, my, Math.max(3, 2 * S.view.scale));
      }
      if (overlayOn('expected')) { const [ex, ey] = toCanvas(...m(f.expected_x_px, f.expected_y_px, f.fibre_id)); ctx.strokeStyle = '#ff9f43'; cross(ctx, ex, ey, Math.max(4, 3 * S.view.scale)); }
      ctx.strokeStyle = '#39c5cf'; circle(ctx, cx, cy, Math.max(4, (f.diameter_px / 2) * S.view.scale));
      o.fibres.push([f.ccd_x_px, f.ccd_y_px]);
      ctx.fillStyle = '#8b949e'; ctx.fillText(String(f.fibre_id), cx + (f.diameter_px / 2) * S.view.scale + 2, cy);
    }
  }
  if (d && d.valid && overlayOn('outline')) {
    const [x0, y0] = toCanvas(d.valid[0] - 0.5, d.valid[1] - 0.5), [x1, y1] = toCanvas(d.valid[2] - 0.5, d.valid[3] - 0.5);
    ctx.strokeStyle = '#8b949e'; ctx.strokeRect(Math.min(x0, x1), Math.min(y0, y1), Math.abs(x1 - x0), Math.abs(y1 - y0));
  }
  const cd = S.shown.tiles ? null : cdMatrix();
  if (cd && overlayOn('compass')) {
    // North and East on the detector from the WCS: the pixel steps that move +Dec and +RA.
    const det = cd[0] * cd[3] - cd[1] * cd[2];
    const n = [-cd[1] / det, cd[0] / det], e = [cd[3] / det, -cd[2] / det];
    const len = (u) => Math.hypot(u[0], u[1]);
    const L = 40 * (window.devicePixelRatio || 1), c = $('frame'), ox = c.width - 70, oy = 70;
    ctx.strokeStyle = '#ffd479'; ctx.fillStyle = '#ffd479';
    for (const [u, lab] of [[n, 'N'], [e, 'E']]) {
      const tx = ox + (u[0] / len(u)) * L, ty = oy - (u[1] / len(u)) * L;
      line(ctx, ox, oy, tx, ty); ctx.fillText(lab, tx + 3, ty + 3);
    }
    o.compass = { north: n, east: e };
  }
  ctx.fillStyle = '#ffd479';
  ctx.fillText(`error vectors x${vs}`, 8, 14);
}
function circle(ctx, x, y, r) { ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.stroke(); }
function cross(ctx, x, y, r) { line(ctx, x - r, y, x + r, y); line(ctx, x, y - r, x, y + r); }
function line(ctx, a, b, c, d) { ctx.beginPath(); ctx.moveTo(a, b); ctx.lineTo(c, d); ctx.stroke(); }
function cdMatrix() {
  const h = S.header;
  if (h.CD1_1 == null) return null;
  return [h.CD1_1, h.CD1_2 ?? 0, h.CD2_1 ?? 0, h.CD2_2];
}
// Pixel (0-based) to RA, Dec by the header's TAN WCS.
function sky(x, y) {
  const h = S.header, cd = cdMatrix();
  if (!cd || h.CRVAL1 == null) return null;
  const dx = x + 1 - h.CRPIX1, dy = y + 1 - h.CRPIX2;
  const xi = (cd[0] * dx + cd[1] * dy) * Math.PI / 180, eta = (cd[2] * dx + cd[3] * dy) * Math.PI / 180;
  const a0 = h.CRVAL1 * Math.PI / 180, d0 = h.CRVAL2 * Math.PI / 180;
  const den = Math.cos(d0) - eta * Math.sin(d0);
  const ra = a0 + Math.atan2(xi, den), dec = Math.atan2(Math.sin(d0) + eta * Math.cos(d0), Math.hypot(xi, den));
  return [((ra * 180 / Math.PI) % 360 + 360) % 360, dec * 180 / Math.PI];
}

// Zoom (wheel) and pan (drag), the cursor's pixel and sky position.
(() => {
  const c = $('frame');
  let drag = null;
  c.addEventListener('wheel', (ev) => {
    if (!S.view) return;
    ev.preventDefault();
    const r = window.devicePixelRatio || 1, cx = ev.offsetX * r, cy = ev.offsetY * r;
    const k = ev.deltaY < 0 ? 1.25 : 0.8, v = S.view;
    v.ox = cx - (cx - v.ox) * k; v.oy = cy - (cy - v.oy) * k; v.scale *= k; draw();
  }, { passive: false });
  c.addEventListener('mousedown', (ev) => { drag = [ev.offsetX, ev.offsetY]; });
  window.addEventListener('mouseup', () => { drag = null; });
  c.addEventListener('mousemove', (ev) => {
    if (!S.view || !S.image) return;
    const r = window.devicePixelRatio || 1;
    if (drag) { S.view.ox += (ev.offsetX - drag[0]) * r; S.view.oy += (ev.offsetY - drag[1]) * r; drag = [ev.offsetX, ev.offsetY]; draw(); }
    const [x, y] = toPixel(ev.offsetX * r, ev.offsetY * r), ix = Math.round(x), iy = Math.round(y);
    const img = S.shown || S.image;
    const inside = ix >= 0 && iy >= 0 && ix < img.nx && iy < img.ny;
    const val = inside ? img.data[iy * img.nx + ix] : NaN;
    const s = inside && !img.tiles ? sky(x, y) : null;
    $('cursor').textContent = `x ${x.toFixed(1)} y ${y.toFixed(1)} value ${Number.isFinite(val) ? val.toFixed(1) : '-'} | ` +
      (s ? `RA ${s[0].toFixed(5)} Dec ${s[1].toFixed(5)}` : 'RA - Dec -');
  });
  $('zoom-fit').onclick = () => { fit(); draw(); };
  $('stretch').onchange = renderImage;
  $('remap').onchange = () => { renderImage(); fit(); draw(); };
  $('contrast').oninput = renderImage;
  for (const el of document.querySelectorAll('[data-overlay]')) el.onchange = draw;
  window.addEventListener('resize', () => { fit(); draw(); drawCharts(); });
})();

// ---------- the MOS fibres, North up (paper Fig. 5c) ----------
function drawFibres() {
  const c = $('fibres'), ctx = c.getContext('2d'), d = S.detail;
  ctx.fillStyle = '#0d1117'; ctx.fillRect(0, 0, c.width, c.height);
  if (!d || !d.fibres || !d.fibres.length) { ctx.fillStyle = '#8a96a3'; ctx.fillText('no fibres (LIFU)', 10, 20); return; }
  // Fibre positions on the sky from the field centre (arcsec East, North): East to the left.
  const ext = Math.max(60, ...d.fibres.map((f) => Math.max(Math.abs(f.east_arcsec), Math.abs(f.north_arcsec)))) * 1.15;
  const s = (c.width / 2) / ext, R = 16;
  ctx.strokeStyle = '#30363d'; line(ctx, c.width / 2, 0, c.width / 2, c.height); line(ctx, 0, c.height / 2, c.width, c.height / 2);
  ctx.fillStyle = '#ffd479'; ctx.fillText('N', c.width / 2 + 4, 12); ctx.fillText('E', 4, c.height / 2 - 4);
  for (const f of d.fibres) {
    const x = c.width / 2 - f.east_arcsec * s, y = c.height / 2 - f.north_arcsec * s;
    ctx.strokeStyle = '#8b949e'; circle(ctx, x, y, R);
    ctx.fillStyle = '#8b949e'; ctx.fillText(String(f.fibre_id), x + R + 2, y + 4);
    // Inside the circle: the expected position (cross) and the measured centroid (dot), the
    // fibre's diameter filling the circle (CCD axes).
    const k = R / (f.diameter_px / 2);
    ctx.strokeStyle = '#ff9f43'; cross(ctx, x, y, 4);
    if (f.x_px != null) {
      ctx.fillStyle = '#3fb950';
      ctx.beginPath(); ctx.arc(x + (f.x_px - f.expected_x_px) * k, y - (f.y_px - f.expected_y_px) * k, 3, 0, 2 * Math.PI); ctx.fill();
    }
  }
}

// ---------- the guide star's radial profile, from the frame's pixels ----------
function drawProfile() {
  const c = $('profile'), ctx = c.getContext('2d');
  ctx.fillStyle = '#0d1117'; ctx.fillRect(0, 0, c.width, c.height);
  const d = S.detail, img = S.image;
  const at = d && d.guide && d.guide.x_px != null ? [d.guide.x_px, d.guide.y_px] :
    d && d.fibres && d.fibres[0] && d.fibres[0].x_px != null ? [d.fibres[0].x_px, d.fibres[0].y_px] : null;
  if (!at || !img) { ctx.fillStyle = '#8a96a3'; ctx.fillText('no guide star measured', 10, 20); S.profile = null; return; }
  const pts = [], R = 12;
  for (let y = Math.floor(at[1] - R); y <= at[1] + R; y++) {
    for (let x = Math.floor(at[0] - R); x <= at[0] + R; x++) {
      if (x < 0 || y < 0 || x >= img.nx || y >= img.ny) continue;
      const r = Math.hypot(x - at[0], y - at[1]);
      if (r <= R) pts.push([r, img.data[y * img.nx + x]]);
    }
  }
  const vals = pts.map((p) => p[1]).filter(Number.isFinite).sort((a, b) => a - b);
  const lo = vals[0] ?? 0, hi = vals[vals.length - 1] ?? 1;
  ctx.fillStyle = '#58a6ff';
  for (const [r, v] of pts) ctx.fillRect(10 + (r / R) * (c.width - 20), c.height - 10 - ((v - lo) / (hi - lo || 1)) * (c.height - 20), 2, 2);
  S.profile = { n: pts.length, peak: hi };
}

// ---------- strip charts ----------
function drawCharts() {
  const rows = S.rows.filter((r) => r.phase === 'guiding');
  const t0 = rows.length ? tOf(rows[0]) : 0;
  const pts = (k, scale = 1) => rows.filter((r) => r[k] != null && Number.isFinite(r[k])).map((r) => [(tOf(r) - t0) / 60, r[k] * scale]);
  const win = Number($('window').value);
  const tEnd = rows.length ? tOf(rows[rows.length - 1]) : 0;
  const recent = rows.filter((r) => tEnd - tOf(r) <= win && Number.isFinite(r.dx_arcsec));
  const rms = (k) => Math.sqrt(recent.reduce((s, r) => s + r[k] * r[k], 0) / Math.max(1, recent.length));
  $('rms').textContent = recent.length ? `rms E ${rms('dx_arcsec').toFixed(3)}" N ${rms('dy_arcsec').toFixed(3)}" over ${recent.length} frames` : 'rms -';
  chart($('chart-xy'), 'error East / North (arcsec), corrections sent', [
    { name: 'E', color: '#58a6ff', pts: pts('dx_arcsec') },
    { name: 'N', color: '#3fb950', pts: pts('dy_arcsec') },
    { name: 'E sent', color: 'rgba(88,166,255,0.45)', pts: pts('applied_dx_arcsec'), dash: true },
    { name: 'N sent', color: 'rgba(63,185,80,0.45)', pts: pts('applied_dy_arcsec'), dash: true },
  ], { refs: [0.3, -0.3], symmetric: true, key: 'xy' });
  chart($('chart-rot'), 'rotation (mdeg)', [{ name: 'rot', color: '#d2a8ff', pts: pts('drot_mdeg') },
    { name: 'sent', color: 'rgba(210,168,255,0.45)', pts: pts('applied_drot_mdeg'), dash: true }], { symmetric: true, key: 'rot' });
  chart($('chart-cond'), 'FWHM (arcsec), transparency, SNR / 100', [
    { name: 'FWHM', color: '#ffd479', pts: pts('fwhm_arcsec') },
    { name: 'transp', color: '#79c0ff', pts: pts('transparency') },
    { name: 'SNR/100', color: '#ff7b72', pts: pts('snr', 0.01) },
  ], { key: 'cond' });
}

function chart(c, title, series, opt) {
  sizeCanvas(c);
  const ctx = c.getContext('2d'), W = c.width, H = c.height, L = 50, B = 18;
  ctx.fillStyle = '#0d1117'; ctx.fillRect(0, 0, W, H);
  const all = series.flatMap((s) => s.pts);
  ctx.fillStyle = '#8a96a3'; ctx.font = `${11 * (window.devicePixelRatio || 1)}px sans-serif`;
  ctx.fillText(title, L, 12);
  if (!all.length) return;
  let x0 = Math.min(...all.map((p) => p[0])), x1 = Math.max(...all.map((p) => p[0]));
  if (x1 - x0 < 1) x1 = x0 + 1;
  let y0 = Math.min(...all.map((p) => p[1]), ...(opt.refs || [])), y1 = Math.max(...all.map((p) => p[1]), ...(opt.refs || []));
  if (opt.symmetric) { const m = Math.max(Math.abs(y0), Math.abs(y1), 1e-3); y0 = -m; y1 = m; }
  if (y1 - y0 < 1e-9) { y0 -= 1; y1 += 1; }
  const X = (x) => L + (x - x0) / (x1 - x0) * (W - L - 6), Y = (y) => H - B - (y - y0) / (y1 - y0) * (H - B - 16);
  ctx.strokeStyle = '#30363d'; line(ctx, L, Y(0), W, Y(0));
  for (const r of opt.refs || []) { ctx.strokeStyle = '#f85149'; ctx.setLineDash([4, 4]); line(ctx, L, Y(r), W, Y(r)); ctx.setLineDash([]); }
  ctx.fillStyle = '#8a96a3';
  ctx.fillText(y1.toPrecision(2), 2, Y(y1) + 10); ctx.fillText(y0.toPrecision(2), 2, Y(y0));
  ctx.fillText(`${x0.toFixed(0)} min`, L, H - 4); ctx.fillText(`${x1.toFixed(0)} min`, W - 50, H - 4);
  let lx = L + 260;
  for (const s of series) {
    if (!s.pts.length) continue;
    ctx.strokeStyle = s.color; ctx.setLineDash(s.dash ? [3, 3] : []);
    ctx.beginPath();
    s.pts.forEach((p, i) => (i ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1]))));
    ctx.stroke(); ctx.setLineDash([]);
    ctx.fillStyle = s.color; ctx.fillText(s.name, lx, 12); lx += 60;
  }
  S.chartLast[opt.key] = Object.fromEntries(series.filter((s) => s.pts.length).map((s) => [s.name, s.pts[s.pts.length - 1][1]]));
}
$('window').onchange = drawCharts;

// ---------- a focus run's curves ----------
function drawFocus() {
  const f = S.focus; if (!f) return;
  $('focuspanel').hidden = false;
  const r = f.result, series = [];
  const colors = ['#58a6ff', '#3fb950', '#ffd479', '#ff7b72', '#d2a8ff', '#79c0ff', '#ffa657', '#8b949e'];
  (r.per_star || []).forEach((c, i) => series.push({ name: c.id, color: colors[i % colors.length], pts: c.points.map((p) => [p[0] * 60, p[1]]) }));
  chart($('focus'), 'FWHM (arcsec) against focus (mm x 60)', series, { key: 'focus' });
  drawPlane(r);
  $('focusnote').textContent = `best focus ${r.best_focus_mm == null ? '-' : r.best_focus_mm.toFixed(4)} mm` +
    (r.tilt_deg == null ? '' : `, plane tilt ${r.tilt_deg.toFixed(4)} deg`) + (r.warnings && r.warnings.length ? ' | ' + r.warnings.join('; ') : '');
}

// For tests: the displayed grey level (0-255) of image pixel (x, y), and the frame's median.
S.pixelAt = (x, y) => {
  if (!offscreen) return null;
  const d = offscreen.getContext('2d').getImageData(Math.round(x), offscreen.height - 1 - Math.round(y), 1, 1).data;
  return d[0];
};
S.medianGrey = () => {
  if (!offscreen) return null;
  const d = offscreen.getContext('2d').getImageData(0, 0, offscreen.width, offscreen.height).data, v = [];
  for (let i = 0; i < d.length; i += 4 * 97) v.push(d[i]);
  v.sort((a, b) => a - b);
  return v[v.length >> 1];
};

// The focal plane: each fibre's best focus at its plate position (colour: blue low, red
// high, about the median), the fitted tilt's direction as an arrow.
function drawPlane(r) {
  const c = $('plane'); sizeCanvas(c);
  const ctx = c.getContext('2d'), W = c.width, H = c.height;
  ctx.fillStyle = '#0d1117'; ctx.fillRect(0, 0, W, H);
  const pts = (r.per_star || []).filter((p) => p.plate_mm && p.fit).map((p) => [p.plate_mm[0], p.plate_mm[1], p.fit.vertex_mm, p.id]);
  S.plane = { points: pts.length };
  if (!pts.length) { ctx.fillStyle = '#8a96a3'; ctx.fillText('no focal plane (LIFU or internal focus)', 8, 16); return; }
  const ext = Math.max(...pts.map((p) => Math.max(Math.abs(p[0]), Math.abs(p[1])))) * 1.15 || 1;
  const f = pts.map((p) => p[2]).sort((a, b) => a - b), med = f[f.length >> 1], span = Math.max(1e-4, ...f.map((v) => Math.abs(v - med)));
  ctx.fillStyle = '#8a96a3'; ctx.fillText('plate (mm), best focus', 6, 12);
  for (const [x, y, v, id] of pts) {
    const t = (v - med) / span, px = W / 2 + (x / ext) * (W / 2), py = H / 2 - (y / ext) * (H / 2);
    ctx.fillStyle = t > 0 ? `rgb(${150 + 100 * t | 0},80,80)` : `rgb(80,80,${150 - 100 * t | 0})`;
    ctx.beginPath(); ctx.arc(px, py, 7, 0, 2 * Math.PI); ctx.fill();
    ctx.fillStyle = '#dfe6ee'; ctx.fillText(`${id} ${(v * 1000).toFixed(0)}um`, px + 9, py + 4);
  }
  if (r.tilt_direction_deg != null) {
    const a = r.tilt_direction_deg * Math.PI / 180;
    ctx.strokeStyle = '#ffd479'; line(ctx, W / 2, H / 2, W / 2 + Math.cos(a) * W / 3, H / 2 - Math.sin(a) * H / 3);
  }
}

// ---------- start ----------
$('token').addEventListener('input', updateControls);
for (const b of document.querySelectorAll('#controls button')) b.onclick = () => command(b.dataset.cmd);
(async () => {
  await refreshStatus();
  S.lastSeq = S.status ? Math.max(0, S.status.last_seq - 2000) : 0;
  try {
    const t = await (await get('/api/v1/telemetry', 20000)).json();
    S.rows = (t.rows || []).filter((r) => !S.status || r.ob_id === S.status.ob_id);
    for (const r of S.rows) if (r.phase === 'acquisition') addAcq(r);
    S.lastSeq = S.status ? S.status.last_seq : 0;
    drawCharts();
    if (S.rows.length) { S.row = S.rows[S.rows.length - 1]; fetchFrame(S.lastSeq, Date.now() / 1000); }
  } catch (e) { /* charts fill from the stream */ }
  connect();
})();
