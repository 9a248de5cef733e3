// cylindtrack live view: sessions table, panorama strip, top-down view, fleet map.
// Plain ES module + canvas 2D, no dependencies. SSE is read with fetch() so that
// the API key can travel in the authorization header.

const $ = (sel) => document.querySelector(sel);
const el = (tag, attrs = {}, text) => {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
};
const isNum = (v) => typeof v === 'number' && Number.isFinite(v);
const fmt = (v, d = 1) => (isNum(v) ? v.toFixed(d) : '–');
// Milliseconds with the digits that matter: 0.18, 2.4, 37.
const fmtMs = (us) => {
  if (!isNum(us)) return '–';
  const v = us / 1000;
  return v >= 10 ? v.toFixed(0) : v >= 1 ? v.toFixed(1) : v.toFixed(2);
};

const TRAIL_LEN = 30;
const MAX_CROSSINGS = 100;
const CROSSING_MARK_MS = 2000;
const IMAGE_MIN_INTERVAL_MS = 200;
const KEY_STORE = 'cylindtrack.apiKey';

// ---------------------------------------------------------------- auth + fetch

let apiKey = '';
{
  const m = /(?:^#|&)key=([^&]*)/.exec(location.hash);
  if (m) {
    apiKey = decodeURIComponent(m[1]);
    sessionStorage.setItem(KEY_STORE, apiKey);
    // Keep the key out of the address bar (and of screenshots, bookmarks).
    const rest = location.hash.replace(/(^#|&)key=[^&]*/, '$1').replace(/^#&?$/, '');
    history.replaceState(null, '', location.pathname + location.search + rest);
  } else {
    apiKey = sessionStorage.getItem(KEY_STORE) || '';
  }
}

class HttpError extends Error {
  constructor(status, message) { super(message); this.status = status; }
}

function showError(msg) {
  const e = $('#error');
  e.textContent = msg;
  e.hidden = !msg;
}

async function api(path, opts = {}) {
  const headers = new Headers(opts.headers || {});
  if (apiKey) headers.set('authorization', `Bearer ${apiKey}`);
  const r = await fetch(path, { cache: 'no-store', ...opts, headers });
  if (r.status === 401 || r.status === 403) {
    let msg = `${r.status} ${r.statusText}`;
    try {
      const body = await r.json();
      if (body && body.message) msg = body.message;
    } catch { /* not JSON */ }
    showError(`Not authorised: ${msg}`);
    throw new HttpError(r.status, msg);
  }
  return r;
}

// ---------------------------------------------------------------- SSE over fetch

// Opens `path` as an event stream; calls onEvent(type, data, id) per event and
// onState('connecting'|'live'|'error'|'closed'). Reconnects 1 s after an error
// or the end of the stream unless stopped (onEvent returning 'stop' stops it).
function sse(path, onEvent, onState = () => {}) {
  let stopped = false;
  let ctrl = null;
  let timer = null;
  const stop = () => {
    stopped = true;
    clearTimeout(timer);
    if (ctrl) ctrl.abort();
  };
  async function run() {
    if (stopped) return;
    ctrl = new AbortController();
    onState('connecting');
    let retry = true;
    try {
      const r = await api(path, { signal: ctrl.signal, headers: { accept: 'text/event-stream' } });
      if (!r.ok || !r.body) throw new HttpError(r.status, `HTTP ${r.status}`);
      onState('live');
      const reader = r.body.pipeThrough(new TextDecoderStream()).getReader();
      let buf = '';
      let type = '', data = [], id = null;
      const line = (s) => {
        if (s === '') {
          if (data.length) {
            if (onEvent(type || 'message', data.join('\n'), id) === 'stop') stop();
          }
          type = ''; data = [];
          return;
        }
        if (s[0] === ':') return; // comment / keep-alive
        const c = s.indexOf(':');
        const field = c < 0 ? s : s.slice(0, c);
        let value = c < 0 ? '' : s.slice(c + 1);
        if (value[0] === ' ') value = value.slice(1);
        if (field === 'event') type = value;
        else if (field === 'data') data.push(value);
        else if (field === 'id') id = value;
      };
      while (!stopped) {
        const { value, done } = await reader.read();
        if (done) break;
        buf += value;
        for (;;) {
          const i = buf.search(/[\r\n]/);
          if (i < 0) break;
          if (buf[i] === '\r' && i === buf.length - 1) break; // maybe \r\n split
          const n = buf[i] === '\r' && buf[i + 1] === '\n' ? 2 : 1;
          line(buf.slice(0, i));
          buf = buf.slice(i + n);
          if (stopped) break;
        }
      }
      if (!stopped) onState('connecting');
    } catch (e) {
      if (stopped || e.name === 'AbortError') return;
      if (e instanceof HttpError && [401, 403, 409].includes(e.status)) retry = false;
      onState('error', e);
    }
    if (!stopped && retry) timer = setTimeout(run, 1000);
  }
  run();
  return { stop };
}

// ---------------------------------------------------------------- colours

const hue = (id) => {
  const n = Number(id);
  return Number.isFinite(n) ? (n * 137.508) % 360 : strHash(String(id)) % 360;
};
const idColor = (id, a = 1) => `hsla(${hue(id).toFixed(1)}, 80%, ${[62, 72, 54][Math.abs(Number(id) || 0) % 3]}%, ${a})`;
function strHash(s) {
  let h = 2166136261;
  for (let i = 0; i < s.length; i++) h = Math.imul(h ^ s.charCodeAt(i), 16777619);
  return h >>> 0;
}
// Sessions get hues a golden angle apart in the order this page first saw them.
const sessHues = new Map();
const sessColor = (sid, a = 1) => {
  if (!sessHues.has(sid)) sessHues.set(sid, (40 + sessHues.size * 137.508) % 360);
  return `hsla(${sessHues.get(sid).toFixed(1)}, 75%, 62%, ${a})`;
};

// ---------------------------------------------------------------- state

const sessions = new Map(); // session_id -> info from GET /v1/sessions
let showStored = false;
let view = 'session';

let sel = null; // the selected session's live state
function newSelection(id) {
  return {
    id, stream: null, state: 'connecting', frame: null, layout: [],
    width: 0, height: 0, lastIndex: null,
    trails: new Map(), // id -> {pts: [{x, y}], cx, seen}
    crossings: [], skipped: 0,
    img: null, imgUrl: null, imgBusy: false, imgLast: 0, imgTimer: null, imgMissing: false,
  };
}

const fleet = new Map(); // session_id -> {pose, tracks, t}
let tenantStream = null;
let tenantFrames = false;

// ---------------------------------------------------------------- sessions table

const isLive = (s) => s.status !== 'stored' && s.status !== 'closed';
let pollTimer = null, polling = false, pollAgain = false;
async function poll() {
  if (polling) { pollAgain = true; return; }
  polling = true;
  clearTimeout(pollTimer);
  try {
    const r = await api('/v1/sessions');
    if (!r.ok) throw new Error(`GET /v1/sessions: HTTP ${r.status}`);
    const list = await r.json();
    const prevSel = sel && sessions.get(sel.id);
    sessions.clear();
    for (const s of Array.isArray(list) ? list : []) sessions.set(String(s.session_id), s);
    // The selected session stays listed (as closed) after it goes away.
    if (prevSel && !sessions.has(sel.id)) sessions.set(sel.id, { ...prevSel, status: 'closed' });
    const now = performance.now();
    for (const [sid, s] of sessions) {
      const f = fleet.get(sid);
      if (!isLive(s) || !s.pose) continue;
      if (!f) fleet.set(sid, { pose: s.pose, tracks: [], t: 0 });
      else if (now - f.t > 2000) f.pose = s.pose; // no recent frame: the poll is fresher
    }
    for (const [sid] of fleet) {
      const s = sessions.get(sid);
      if (!s || !isLive(s)) fleet.delete(sid);
    }
    showError('');
    renderTable();
    if (view === 'map') scheduleDraw();
  } catch (e) {
    if (!(e instanceof HttpError)) showError(String(e.message || e));
  } finally {
    polling = false;
  }
  if (pollAgain) { pollAgain = false; poll(); } else pollTimer = setTimeout(poll, 1000);
}

function renderTable() {
  const tbody = $('#sessions tbody');
  const rows = new Map([...tbody.rows].map((tr) => [tr.dataset.sessionId, tr]));
  const shown = [...sessions.values()]
    .filter((s) => s.status !== 'stored' || showStored || (sel && sel.id === String(s.session_id)))
    .sort((a, b) => String(a.session_id).localeCompare(String(b.session_id)));
  const keep = new Set();
  shown.forEach((s, i) => {
    const sid = String(s.session_id);
    keep.add(sid);
    let tr = rows.get(sid);
    if (!tr) {
      tr = el('tr', { 'data-session-id': sid });
      for (const c of ['id', 'input', 'fps', 'tracks', 'latency']) tr.appendChild(el('td', { class: c }));
      tr.addEventListener('click', () => select(sid));
    }
    if (tbody.rows[i] !== tr) tbody.insertBefore(tr, tbody.rows[i] || null);
    const closed = sel && sel.id === sid && sel.state === 'closed';
    tr.dataset.status = closed ? 'closed' : s.status || 'active';
    tr.classList.toggle('selected', !!sel && sel.id === sid);
    const set = (c, v) => { const td = tr.querySelector(`td.${c}`); if (td.textContent !== v) td.textContent = v; };
    set('id', sid);
    tr.querySelector('td.id').title = `${sid} · ${s.width ?? '?'}×${s.height ?? '?'} · ${s.preset ?? ''} · ${s.status ?? ''}`;
    set('input', String(s.input ?? ''));
    set('fps', fmt(s.frame_rate, 1));
    set('tracks', isNum(s.live_tracks) ? String(s.live_tracks) : '–');
    set('latency', fmtMs(s.latency_us));
  });
  for (const [sid, tr] of rows) if (!keep.has(sid)) tr.remove();
  $('#sessions-empty').hidden = shown.length > 0;
}

// ---------------------------------------------------------------- tenant events

function startTenantStream() {
  if (tenantStream) tenantStream.stop();
  tenantFrames = view === 'map';
  tenantStream = sse(tenantFrames ? '/v1/events?frames=true' : '/v1/events', onTenantEvent);
}

function onTenantEvent(type, data) {
  let d = data;
  if (typeof data === 'string') { try { d = JSON.parse(data); } catch { return; } }
  if (type === 'session' && d) {
    const sid = String(d.session_id);
    if (d.kind === 'closed') {
      if (!(sel && sel.id === sid)) sessions.delete(sid);
      fleet.delete(sid);
      renderTable();
      scheduleDraw();
    }
    poll();
  } else if (type === 'frame' && d && d.session_id !== undefined) {
    const sid = String(d.session_id);
    const tracks = (d.tracks || []).filter((t) => t.map && isNum(t.map.x) && isNum(t.map.y));
    const prev = fleet.get(sid);
    fleet.set(sid, { pose: d.pose || (prev && prev.pose) || null, tracks, t: performance.now() });
    if (view === 'map') scheduleDraw();
  }
}

// ---------------------------------------------------------------- session view

function select(sid) {
  if (sel) {
    if (sel.stream) sel.stream.stop();
    clearTimeout(sel.imgTimer);
    if (sel.imgUrl) URL.revokeObjectURL(sel.imgUrl);
  }
  sel = newSelection(sid);
  const info = sessions.get(sid);
  if (info) { sel.width = info.width || 0; sel.height = info.height || 0; }
  $('#session-title').textContent = sid;
  $('#seam-crossings').replaceChildren();
  $('#skipped').textContent = '0';
  updateHooks();
  setStatus('connecting');
  const me = sel;
  me.stream = sse(`/v1/sessions/${encodeURIComponent(sid)}/events`,
    (type, data) => (sel === me ? onSessionEvent(type, data) : 'stop'),
    (state) => { if (sel === me && me.state !== 'closed') setStatus(state); });
  setView('session');
  renderTable();
}

function setStatus(state) {
  sel.state = state;
  const s = $('#status');
  s.dataset.state = state;
  s.textContent = `${sel.id}: ${state}${sel.lastIndex !== null ? ` · frame ${sel.lastIndex}` : ''}`;
}

function onSessionEvent(type, data) {
  let d;
  try { d = JSON.parse(data); } catch { return; }
  if (type === 'frame') onFrame(d);
  else if (type === 'skipped') {
    sel.skipped += Number(d && d.skipped) || 0;
    $('#skipped').textContent = String(sel.skipped);
  } else if (type === 'closed') {
    setStatus('closed');
    renderTable();
    return 'stop';
  }
}

// Splits a box into [x0, x1] spans inside [0, W): one span, or two at both edges.
function spans(box, W) {
  let x0 = box.x, x1 = box.x + box.w;
  if (!(W > 0)) return [[x0, x1]];
  if (x1 - x0 >= W) return [[0, W]];
  const k = Math.floor(x0 / W);
  x0 -= k * W; x1 -= k * W;
  return x1 > W ? [[x0, W], [0, x1 - W]] : [[x0, x1]];
}
const wrapX = (x, W) => (W > 0 ? ((x % W) + W) % W : x);

function onFrame(f) {
  const s = sel;
  if (!f || !isNum(f.frame_index)) return;
  if (s.lastIndex !== null && f.frame_index === s.lastIndex) return; // resent on reconnect
  if (s.lastIndex !== null && f.frame_index < s.lastIndex) { s.trails.clear(); }
  if (f.width > 0) s.width = f.width;
  if (f.height > 0) s.height = f.height;
  const W = s.width;
  const tracks = Array.isArray(f.tracks) ? f.tracks : [];
  s.layout = [];
  for (const t of tracks) {
    const b = t.box || { x: 0, y: 0, w: 0, h: 0 };
    const cx = wrapX(b.x + b.w / 2, W);
    const cy = b.y + b.h / 2;
    const key = String(t.id);
    let tr = s.trails.get(key);
    if (!tr) { tr = { pts: [], cx: null, seen: 0 }; s.trails.set(key, tr); }
    if (tr.cx !== null && W > 0 && Math.abs(cx - tr.cx) > W / 2) {
      addCrossing(t.id, f.frame_index, cx < tr.cx ? 'right edge → left edge' : 'left edge → right edge', cy);
    }
    tr.cx = cx; tr.seen = f.frame_index;
    tr.pts.push({ x: cx, y: cy });
    if (tr.pts.length > TRAIL_LEN) tr.pts.shift();
    s.layout.push({ t, spans: spans(b, W), cx, cy });
  }
  for (const r of f.removed || []) s.trails.delete(String(r));
  for (const [k, tr] of s.trails) if (f.frame_index - tr.seen > 90) s.trails.delete(k);
  s.frame = f;
  s.lastIndex = f.frame_index;
  // The selected session is on the map even before the map's stream has its frames.
  onTenantEvent('frame', { ...f, session_id: f.session_id ?? s.id });
  if (f.has_image) requestImage();
  updateHooks();
  scheduleDraw();
}

function addCrossing(id, frame, dir, cy) {
  const s = sel;
  s.crossings.push({ id, frame, dir, cy, t: performance.now() });
  if (s.crossings.length > MAX_CROSSINGS) s.crossings.shift();
  const ul = $('#seam-crossings');
  const li = el('li', { 'data-track-id': String(id), 'data-frame': String(frame) });
  const sw = el('span', { class: 'sw' });
  sw.style.background = idColor(id);
  li.append(sw, `#${id} · frame ${frame} · ${dir}`);
  ul.prepend(li);
  while (ul.children.length > MAX_CROSSINGS) ul.lastElementChild.remove();
}

// The test hooks and the numbers above the strip, from the same layout as the drawing.
function updateHooks() {
  const s = sel;
  const f = s && s.frame;
  const ul = $('#strip-tracks');
  const frag = document.createDocumentFragment();
  for (const L of (s && s.layout) || []) {
    const li = el('li', { 'data-track-id': String(L.t.id), 'data-edges': String(L.spans.length) },
      `#${L.t.id}${L.spans.length > 1 ? ' ⇆' : ''}${L.t.state && L.t.state !== 'tracked' ? ` ${L.t.state}` : ''}`);
    li.style.color = li.style.borderColor = idColor(L.t.id);
    frag.appendChild(li);
  }
  ul.replaceChildren(frag);
  $('#track-count').textContent = String(s ? s.layout.length : 0);
  $('#frame-index').textContent = f ? String(f.frame_index) : '–';
  $('#tracker-us').textContent = f && f.timings && isNum(f.timings.tracker_us) ? String(f.timings.tracker_us) : '–';
  $('#server-us').textContent = f && f.timings && isNum(f.timings.server_us) ? String(f.timings.server_us) : '–';
  $('#replayed').hidden = !(f && f.replayed);
  const st = $('#status');
  st.dataset.frame = f ? String(f.frame_index) : '';
  if (s) st.textContent = `${s.id}: ${s.state}${f ? ` · frame ${f.frame_index}` : ''}`;
}

function requestImage() {
  const s = sel;
  if (s.imgBusy || s.imgTimer) return;
  const wait = s.imgLast + IMAGE_MIN_INTERVAL_MS - performance.now();
  if (wait > 0) {
    s.imgTimer = setTimeout(() => { s.imgTimer = null; if (sel === s) requestImage(); }, wait);
    return;
  }
  s.imgBusy = true;
  s.imgLast = performance.now();
  (async () => {
    try {
      const r = await api(`/v1/sessions/${encodeURIComponent(s.id)}/image`);
      if (!r.ok) { s.imgMissing = true; return; }
      const url = URL.createObjectURL(await r.blob());
      const img = new Image();
      img.src = url;
      await img.decode();
      if (sel !== s) { URL.revokeObjectURL(url); return; }
      if (s.imgUrl) URL.revokeObjectURL(s.imgUrl);
      s.img = img; s.imgUrl = url; s.imgMissing = false;
      scheduleDraw();
    } catch { /* next frame tries again */ } finally {
      s.imgBusy = false;
    }
  })();
}

// ---------------------------------------------------------------- drawing

let drawQueued = false;
function scheduleDraw() {
  if (drawQueued) return;
  drawQueued = true;
  requestAnimationFrame(() => {
    drawQueued = false;
    if (view === 'session') { drawStrip(); drawTopdown(); } else drawMap();
  });
}
setInterval(() => { if (sel && sel.crossings.length) scheduleDraw(); }, 250);

// Sizes a canvas to its CSS box (cssH given or its own) at device resolution.
function fit(canvas, cssH) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth || canvas.parentElement.clientWidth;
  if (cssH !== undefined) canvas.style.height = `${cssH}px`;
  const h = cssH !== undefined ? cssH : canvas.clientHeight;
  const W = Math.max(1, Math.round(w * dpr)), H = Math.max(1, Math.round(h * dpr));
  if (canvas.width !== W || canvas.height !== H) { canvas.width = W; canvas.height = H; }
  const ctx = canvas.getContext('2d');
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  return { ctx, w, h };
}

function label(ctx, text, x, y, color, align = 'left') {
  ctx.font = '600 12px system-ui, sans-serif';
  ctx.textAlign = align;
  ctx.textBaseline = 'bottom';
  const m = ctx.measureText(text).width;
  const bx = align === 'center' ? x - m / 2 : align === 'right' ? x - m : x;
  ctx.fillStyle = 'rgba(8, 10, 14, 0.78)';
  ctx.fillRect(bx - 3, y - 15, m + 6, 15);
  ctx.fillStyle = color;
  ctx.fillText(text, x, y - 1);
}

// Labels that would cover one another take the next free line below
// where they want to be (at most a dozen lines down), in reading order.
function placeLabels(ctx, wanted, w, h) {
  ctx.font = '600 12px system-ui, sans-serif';
  const placed = [];
  wanted.sort((a, b) => a.y - b.y || a.x - b.x);
  for (const L of wanted) {
    const wid = ctx.measureText(L.text).width + 6;
    // Whole within the strip, right edge included.
    L.x = Math.max(3, Math.min(L.x, w - wid + 3));
    const x0 = L.x - 3;
    let y = L.y;
    const clashes = (yy) => placed.some((p) => x0 < p.x + p.w && p.x < x0 + wid && yy - 15 < p.y && p.y - 15 < yy);
    for (let line = 0; line < 12 && clashes(y); line++) y += 15;
    y = Math.min(y, h);
    placed.push({ x: x0, w: wid, y });
    label(ctx, L.text, L.x, y, L.color);
  }
  return placed;
}

function drawStrip() {
  const canvas = $('#strip');
  const s = sel;
  const W = (s && s.width) || 2, H = (s && s.height) || 1;
  const cssW = canvas.parentElement.clientWidth;
  const { ctx, w, h } = fit(canvas, Math.round((cssW * H) / W));
  const k = w / W;
  ctx.clearRect(0, 0, w, h);
  if (s && s.frame && s.frame.has_image && s.img) {
    ctx.drawImage(s.img, 0, 0, w, h);
    ctx.fillStyle = 'rgba(0, 0, 0, 0.15)';
    ctx.fillRect(0, 0, w, h);
  } else {
    ctx.fillStyle = '#0d1117';
    ctx.fillRect(0, 0, w, h);
  }
  // Longitude lines every 45°, horizon, and the seam at both edges.
  ctx.strokeStyle = 'rgba(255, 255, 255, 0.08)';
  ctx.lineWidth = 1;
  ctx.beginPath();
  for (let i = 1; i < 8; i++) { ctx.moveTo((i * w) / 8 + 0.5, 0); ctx.lineTo((i * w) / 8 + 0.5, h); }
  ctx.moveTo(0, h / 2 + 0.5); ctx.lineTo(w, h / 2 + 0.5);
  ctx.stroke();
  ctx.strokeStyle = 'rgba(240, 180, 76, 0.55)';
  ctx.setLineDash([4, 4]);
  ctx.beginPath();
  ctx.moveTo(1, 0); ctx.lineTo(1, h); ctx.moveTo(w - 1, 0); ctx.lineTo(w - 1, h);
  ctx.stroke();
  ctx.setLineDash([]);
  if (!s || !s.frame) {
    ctx.fillStyle = '#8793a3';
    ctx.font = '14px system-ui, sans-serif';
    ctx.textAlign = 'center';
    ctx.fillText(s ? 'waiting for frames…' : 'select a session', w / 2, h / 2 - 8);
    return;
  }
  // Trails, not drawn across the seam.
  ctx.lineWidth = 2;
  for (const [id, tr] of s.trails) {
    if (tr.seen !== s.frame.frame_index || tr.pts.length < 2) continue;
    ctx.strokeStyle = idColor(id, 0.55);
    ctx.beginPath();
    tr.pts.forEach((p, i) => {
      const jump = i > 0 && Math.abs(p.x - tr.pts[i - 1].x) > W / 2;
      if (i === 0 || jump) ctx.moveTo(p.x * k, p.y * k); else ctx.lineTo(p.x * k, p.y * k);
    });
    ctx.stroke();
  }
  // Boxes: split ones at both edges, one label on the wider part.
  const labels = [];
  for (const L of s.layout) {
    const t = L.t, b = t.box || { y: 0, h: 0 };
    const lost = t.state && t.state !== 'tracked';
    ctx.strokeStyle = idColor(t.id, lost ? 0.6 : 1);
    ctx.lineWidth = lost ? 1.5 : 2;
    ctx.setLineDash(lost ? [5, 4] : []);
    for (const [x0, x1] of L.spans) ctx.strokeRect(x0 * k, b.y * k, (x1 - x0) * k, b.h * k);
    ctx.setLineDash([]);
    const main = L.spans.reduce((a, c) => (c[1] - c[0] > a[1] - a[0] ? c : a));
    const depth = isNum(t.depth) ? ` ${t.depth.toFixed(1)} m` : '';
    labels.push({ text: `#${t.id}${depth}`, x: main[0] * k, y: Math.max(b.y * k, 16), color: idColor(t.id) });
  }
  placeLabels(ctx, labels, w, h);
  // Recent seam crossings: a marker at both edges for ~2 s.
  const now = performance.now();
  for (const c of s.crossings) {
    const age = now - c.t;
    if (age > CROSSING_MARK_MS) continue;
    const a = 1 - age / CROSSING_MARK_MS, y = c.cy * k;
    ctx.fillStyle = idColor(c.id, a);
    for (const [x, dir] of [[0, 1], [w, -1]]) {
      ctx.beginPath();
      ctx.moveTo(x, y - 9); ctx.lineTo(x + dir * 12, y); ctx.lineTo(x, y + 9);
      ctx.closePath();
      ctx.fill();
    }
    ctx.globalAlpha = a;
    label(ctx, `#${c.id} ⇆`, 16, y - 10, idColor(c.id));
    label(ctx, `#${c.id} ⇆`, w - 16, y - 10, idColor(c.id), 'right');
    ctx.globalAlpha = 1;
  }
}

function drawTopdown() {
  const canvas = $('#topdown');
  const { ctx, w, h } = fit(canvas);
  ctx.clearRect(0, 0, w, h);
  const s = sel;
  const pts = [];
  for (const L of (s && s.layout) || []) {
    const t = L.t;
    if (isNum(t.depth) && isNum(t.ground_x) && isNum(t.ground_z)) pts.push(t);
  }
  let range = 6;
  for (const t of pts) range = Math.max(range, Math.hypot(t.ground_x, t.ground_z) * 1.15);
  range = Math.ceil(range / 2) * 2;
  const cx = w / 2, cy = h / 2, k = (Math.min(w, h) / 2 - 8) / range;
  ctx.strokeStyle = 'rgba(255, 255, 255, 0.12)';
  ctx.fillStyle = '#8793a3';
  ctx.font = '11px system-ui, sans-serif';
  ctx.textAlign = 'left';
  ctx.textBaseline = 'middle';
  ctx.lineWidth = 1;
  const step = range > 24 ? Math.ceil(range / 12 / 2) * 2 : 2;
  for (let r = step; r <= range; r += step) {
    ctx.beginPath();
    ctx.arc(cx, cy, r * k, 0, Math.PI * 2);
    ctx.stroke();
    ctx.fillText(`${r} m`, cx + 3, cy - r * k + 8);
  }
  ctx.beginPath();
  ctx.moveTo(cx, 4); ctx.lineTo(cx, h - 4); ctx.moveTo(4, cy); ctx.lineTo(w - 4, cy);
  ctx.stroke();
  // The robot, facing +Z (up on screen).
  ctx.fillStyle = '#dde3ea';
  ctx.beginPath();
  ctx.moveTo(cx, cy - 11); ctx.lineTo(cx + 7, cy + 7); ctx.lineTo(cx - 7, cy + 7);
  ctx.closePath();
  ctx.fill();
  for (const t of pts) {
    const x = cx + t.ground_x * k, y = cy - t.ground_z * k;
    const lost = t.state && t.state !== 'tracked';
    ctx.fillStyle = idColor(t.id, lost ? 0.5 : 1);
    ctx.beginPath();
    ctx.arc(x, y, 5, 0, Math.PI * 2);
    ctx.fill();
    label(ctx, `#${t.id}`, x + 7, y - 3, idColor(t.id));
  }
  if (!s || !s.frame) return;
  if (!pts.length) {
    ctx.fillStyle = '#8793a3';
    ctx.textAlign = 'center';
    ctx.fillText('no tracks with depth', cx, h - 14);
  }
}

// ---------------------------------------------------------------- fleet map

// The server's fleet tracks (one per person across every robot), from
// /v1/fleet/events while the map is shown; empty when fleet fusion is off (409).
const fleetTracks = new Map(); // fleet_id -> {x, y, vx, vy, active, feeds}
let fleetStream = null;
function startFleetStream(on) {
  if (fleetStream) fleetStream.stop();
  fleetStream = null;
  fleetTracks.clear();
  if (!on) return;
  fleetStream = sse('/v1/fleet/events', (type, data) => {
    let d;
    try { d = JSON.parse(data); } catch { return; }
    if (type === 'snapshot') fleetTracks.clear();
    for (const t of d.tracks || []) fleetTracks.set(t.fleet_id, t);
    for (const id of d.removed || []) fleetTracks.delete(id);
    if (view === 'map') scheduleDraw();
  });
}

let mapView = null; // {x0, x1, y0, y1} in metres, eased toward the fit
function drawMap() {
  const canvas = $('#map');
  const cssW = canvas.parentElement.clientWidth;
  const { ctx, w, h } = fit(canvas, Math.max(320, Math.min(720, Math.round(cssW * 0.62))));
  ctx.clearRect(0, 0, w, h);
  const robots = [...fleet.entries()].filter(([, r]) => r.pose && isNum(r.pose.x) && isNum(r.pose.y));
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  const add = (x, y) => { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); };
  for (const [, r] of fleet) {
    if (r.pose && isNum(r.pose.x) && isNum(r.pose.y)) add(r.pose.x, r.pose.y);
    for (const t of r.tracks) add(t.map.x, t.map.y);
  }
  for (const f of fleetTracks.values()) if (f.active) add(f.x, f.y);
  if (x0 === Infinity) { x0 = -5; x1 = 5; y0 = -5; y1 = 5; }
  const margin = Math.max(2, 0.1 * Math.max(x1 - x0, y1 - y0));
  x0 -= margin; x1 += margin; y0 -= margin; y1 += margin;
  // Same scale on both axes: widen the short side to the canvas's aspect.
  const span = Math.max(10 / Math.min(w, h), (x1 - x0) / w, (y1 - y0) / h); // metres per px
  const mx = (x0 + x1) / 2, my = (y0 + y1) / 2;
  const target = { x0: mx - (span * w) / 2, x1: mx + (span * w) / 2, y0: my - (span * h) / 2, y1: my + (span * h) / 2 };
  if (!mapView) mapView = target;
  else {
    const inside = target.x0 >= mapView.x0 && target.x1 <= mapView.x1 && target.y0 >= mapView.y0 && target.y1 <= mapView.y1;
    const a = inside ? 0.08 : 0.5;
    for (const key of ['x0', 'x1', 'y0', 'y1']) mapView[key] += (target[key] - mapView[key]) * a;
    if (Math.abs(mapView.x0 - target.x0) > 1e-3 * span * w) scheduleDraw();
  }
  const V = mapView, k = w / (V.x1 - V.x0);
  const sx = (x) => (x - V.x0) * k, sy = (y) => h - (y - V.y0) * k;
  // Metres grid, a step of 1/2/5 × 10^n that keeps lines ≥ 50 px apart.
  let step = 1;
  for (const m of [0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000]) { step = m; if (m * k >= 50) break; }
  ctx.lineWidth = 1;
  ctx.font = '11px system-ui, sans-serif';
  ctx.fillStyle = '#6f7b8b';
  ctx.textBaseline = 'top';
  ctx.textAlign = 'left';
  for (let x = Math.ceil(V.x0 / step) * step; x <= V.x1; x += step) {
    ctx.strokeStyle = Math.abs(x) < 1e-9 ? 'rgba(255,255,255,0.28)' : 'rgba(255,255,255,0.08)';
    ctx.beginPath(); ctx.moveTo(sx(x) + 0.5, 0); ctx.lineTo(sx(x) + 0.5, h); ctx.stroke();
    ctx.fillText(`${+x.toFixed(2)} m`, sx(x) + 3, h - 15);
  }
  for (let y = Math.ceil(V.y0 / step) * step; y <= V.y1; y += step) {
    ctx.strokeStyle = Math.abs(y) < 1e-9 ? 'rgba(255,255,255,0.28)' : 'rgba(255,255,255,0.08)';
    ctx.beginPath(); ctx.moveTo(0, sy(y) + 0.5); ctx.lineTo(w, sy(y) + 0.5); ctx.stroke();
    if (sy(y) < h - 30) ctx.fillText(`${+y.toFixed(2)} m`, 3, sy(y) + 2);
  }
  // Each robot's tracks, coloured by their fleet id when they have one
  // (every robot's view of one person alike), by the robot otherwise.
  let nTracks = 0;
  for (const [sid, r] of fleet) {
    for (const t of r.tracks) {
      const x = sx(t.map.x), y = sy(t.map.y);
      const lost = t.state && t.state !== 'tracked';
      const color = (a) => (t.fleet_id ? idColor(t.fleet_id, a) : sessColor(sid, a));
      if (isNum(t.map.vx) && isNum(t.map.vy)) {
        ctx.strokeStyle = color(0.6);
        ctx.beginPath(); ctx.moveTo(x, y); ctx.lineTo(x + t.map.vx * k, y - t.map.vy * k); ctx.stroke();
      }
      ctx.fillStyle = color(lost ? 0.45 : 1);
      ctx.beginPath(); ctx.arc(x, y, 4.5, 0, Math.PI * 2); ctx.fill();
      ctx.strokeStyle = sessColor(sid);
      ctx.stroke();
      label(ctx, `#${t.id}`, x + 6, y - 3, sessColor(sid));
      nTracks++;
    }
  }
  // The fused fleet tracks: a ring at each person's fused position, one
  // sigma wide, with the fleet id.
  for (const f of fleetTracks.values()) {
    if (!f.active) continue;
    const x = sx(f.x), y = sy(f.y);
    const sigma = Math.sqrt(Math.max(0, (f.covariance[0] + f.covariance[2]) / 2));
    ctx.strokeStyle = idColor(f.fleet_id, 0.9);
    ctx.lineWidth = 2;
    ctx.beginPath(); ctx.arc(x, y, Math.max(7, sigma * k), 0, Math.PI * 2); ctx.stroke();
    ctx.lineWidth = 1;
    label(ctx, `fleet ${f.fleet_id}`, x + 9, y + 9, idColor(f.fleet_id));
  }
  $('#map-fleet-count').textContent = String([...fleetTracks.values()].filter((f) => f.active).length);
  const ul = $('#map-robots');
  const frag = document.createDocumentFragment();
  for (const [sid, r] of robots) {
    const p = r.pose, yaw = isNum(p.yaw) ? p.yaw : 0;
    const x = sx(p.x), y = sy(p.y);
    ctx.save();
    ctx.translate(x, y);
    ctx.rotate(-yaw); // yaw is counter-clockwise with +y up; the screen's y points down
    ctx.fillStyle = sessColor(sid);
    ctx.strokeStyle = '#0b0e12';
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    ctx.moveTo(18, 0); ctx.lineTo(-11, 10); ctx.lineTo(-6, 0); ctx.lineTo(-11, -10);
    ctx.closePath();
    ctx.fill();
    ctx.stroke();
    ctx.restore();
    label(ctx, sid, x, y - 18, sessColor(sid), 'center');
    const li = el('li', { 'data-session-id': sid, 'data-x': String(p.x), 'data-y': String(p.y), 'data-yaw': String(yaw) },
      `${sid} (${p.x.toFixed(1)}, ${p.y.toFixed(1)}) ${((yaw * 180) / Math.PI).toFixed(0)}° · ${r.tracks.length} tracks`);
    li.style.color = li.style.borderColor = sessColor(sid);
    frag.appendChild(li);
  }
  ul.replaceChildren(frag);
  $('#map-track-count').textContent = String(nTracks);
  $('#map-robot-count').textContent = String(robots.length);
  if (!robots.length) {
    ctx.fillStyle = '#8793a3';
    ctx.font = '14px system-ui, sans-serif';
    ctx.textAlign = 'center';
    ctx.fillText('no robot poses yet', w / 2, h / 2);
  }
}

// ---------------------------------------------------------------- wiring

function setView(v) {
  if (view === v) return;
  view = v;
  $('#session-view').hidden = v !== 'session';
  $('#map-view').hidden = v !== 'map';
  $('#show-session').classList.toggle('active', v === 'session');
  $('#show-map').classList.toggle('active', v === 'map');
  if ((v === 'map') !== tenantFrames) startTenantStream();
  startFleetStream(v === 'map');
  scheduleDraw();
}

$('#show-map').addEventListener('click', () => setView('map'));
$('#show-session').addEventListener('click', () => setView('session'));
$('#show-stored').addEventListener('change', (e) => { showStored = e.target.checked; renderTable(); });
const keyInput = $('#api-key');
keyInput.value = apiKey;
keyInput.addEventListener('change', () => {
  apiKey = keyInput.value.trim();
  if (apiKey) sessionStorage.setItem(KEY_STORE, apiKey); else sessionStorage.removeItem(KEY_STORE);
  showError('');
  startTenantStream();
  startFleetStream(view === 'map');
  poll();
  if (sel) select(sel.id);
});
new ResizeObserver(() => scheduleDraw()).observe($('main'));

startTenantStream();
poll();
scheduleDraw();
