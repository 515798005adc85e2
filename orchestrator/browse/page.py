"""The run browser's one page: HTML, CSS and script, no outside asset (it works offline, from the server or as files).

The page loads the compact index (`RunIndex.compact`: columns, about 44 bytes a cycle) and draws only the rows of
the list that are on screen, so 9 000 cycles paint as fast as 16. A cycle's record and photographs are fetched when
it is shown; its load trace and the fill's filmstrip after that; the audit's findings when the audit is done (it
runs in the background). Served, it polls for cycles committed since (the live view); written as files
(`browse --static`), its data come from script files beside it, loaded as they are needed.
"""

from __future__ import annotations

CSS = r"""
*{box-sizing:border-box}body{margin:0;font:13px/1.35 system-ui,sans-serif;color:#222;background:#fafafa}
header{padding:6px 12px;background:#263238;color:#eceff1;display:flex;gap:14px;align-items:baseline;flex-wrap:wrap}
header b{font-size:15px}#live{color:#ff5252;font-weight:bold}#live.off{display:none}
#wrap{display:grid;grid-template-columns:400px 1fr;height:calc(100vh - 32px)}
aside{border-right:1px solid #ccc;display:flex;flex-direction:column;min-height:0;background:#fff}
.filters{padding:8px;border-bottom:1px solid #ddd;display:grid;grid-template-columns:1fr 1fr;gap:4px 8px}
.filters label{display:flex;flex-direction:column;font-size:11px;color:#555}.filters .wide{grid-column:1/3}
.tabs{grid-column:1/3;display:flex;gap:4px}.tabs button{flex:1;padding:3px;border:1px solid #aaa;background:#eee}
.tabs button.on{background:#263238;color:#fff}#shown{grid-column:1/3;color:#555;font-size:11px}
#list{flex:1;overflow-y:auto;position:relative;min-height:0}#spacer{position:relative}
.row{position:absolute;left:0;right:0;height:24px;padding:3px 8px;white-space:nowrap;overflow:hidden;cursor:pointer;
border-bottom:1px solid #f0f0f0;font-variant-numeric:tabular-nums}.row:hover{background:#e3f2fd}
.row.sel{background:#bbdefb}.row .inv{color:#b00020}.row code{font-size:12px}
.badge{display:inline-block;min-width:16px;padding:0 4px;border-radius:8px;color:#fff;font-size:11px;text-align:center}
.defect{color:#b00020}.warning{color:#a15c00}.info{color:#555}.badge.defect{background:#b00020;color:#fff}
.badge.warning{background:#e08a00;color:#fff}.badge.info{background:#90a4ae;color:#fff}
main{overflow-y:auto;padding:8px 14px}h2{font-size:16px;margin:4px 0 8px}
.stepper{display:flex;gap:8px;align-items:center;margin-bottom:8px}.stepper input{flex:1;max-width:420px}
#views{display:flex;gap:8px;flex-wrap:wrap}figure{margin:0}figcaption{font-size:11px;color:#555;overflow-wrap:anywhere}
#views figure{width:clamp(200px,calc((100vw - 480px) / 3),420px)}.ph{position:relative;width:100%;background:#ddd}.ph img{display:block;width:100%;height:auto}
.ph svg{position:absolute;left:0;top:0;width:100%;height:100%;pointer-events:none}
.ph polygon{fill:none;stroke:#ff8c00;stroke-width:2;vector-effect:non-scaling-stroke}
#strip{display:flex;gap:4px;margin:8px 0;overflow-x:auto}#strip figure{cursor:pointer;border:2px solid transparent}
#strip figure.sel{border-color:#1e88e5}#strip img{display:block;width:96px;height:auto}
#detail{display:grid;grid-template-columns:minmax(280px,420px) 1fr;gap:12px;align-items:start}
table{border-collapse:collapse}td,th{border:1px solid #ddd;padding:2px 6px;text-align:left;vertical-align:top}
th{background:#f3f3f3;font-weight:normal;color:#444}#cfind ul{margin:4px 0;padding-left:18px}
.muted{color:#777}button{cursor:pointer}
"""

BODY = r"""
<header><b id="run">run</b><span id="status">loading…</span><span id="counts"></span>
<span id="live" class="off">● live</span><span id="auditstate"></span></header>
<div id="wrap"><aside>
<div class="filters">
 <div class="tabs"><button data-mode="cycles" class="on">cycles</button><button data-mode="fills">fills</button></div>
 <label>position<select id="fpos"><option value="">all</option></select></label>
 <label>validity<select id="fvalid"><option value="">all</option><option value="1">valid</option>
  <option value="0">invalid</option></select></label>
 <label class="wide">finding<select id="ffind"><option value="">with or without findings</option></select></label>
 <label>id contains<input id="fq" placeholder="cycle or fill id"></label>
 <label>live<span><input type="checkbox" id="follow"> show the newest cycle</span></label>
 <div id="shown"></div>
</div>
<div id="list"><div id="spacer"></div></div>
</aside><main>
<section id="viewer"><h2 id="title">no cycle yet</h2>
<div class="stepper"><button id="prev" title="previous state (←)">◀ previous</button>
<input type="range" id="slider" min="0" max="0" value="0" aria-label="state of the fill">
<button id="next" title="next state (→)">next ▶</button><span id="stateinfo" class="muted"></span></div>
<div id="strip"></div><div id="views"></div></section>
<section id="detail"><div id="facts"></div><div><div id="trace"></div><div id="cfind"></div></div></section>
</main></div>
"""

SCRIPT = r"""
"use strict";
const $ = s => document.querySelector(s);
const B = window.BROWSE = window.BROWSE || {};
const STATIC = B.mode === "static";
const ROW_H = 24, SEV = ["defect", "warning", "info"], COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728"];
const esc = s => String(s ?? "").replace(/[&<>"']/g, c => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));
const S = {n: 0, id: [], index: [], pos: [], fill: [], dump: [], valid: [], bucket: [], reason: {}, fills: [],
           fillIx: new Map(), rowOf: new Map(), visible: [], mode: "cycles", cur: null, token: 0, head: {},
           findings: null, details: new Map(), traces: new Map()};

async function getJSON(url) {
  const r = await fetch(url, {cache: "no-store"});
  if (!r.ok) throw new Error(url + ": " + r.status + " " + (await r.text()).slice(0, 200));
  return r.json();
}
const pending = {};
B.put = (key, data) => { if (pending[key]) pending[key](data); };
const chunks = new Map();
function chunk(kind, id) {
  const key = kind + Math.floor(S.rowOf.get(id) / B.data.chunk);
  if (!chunks.has(key)) chunks.set(key, new Promise((ok, fail) => {
    pending[key] = ok;
    const s = document.createElement("script");
    s.src = "data/" + key + ".js";
    s.onerror = () => fail(new Error("cannot load " + s.src));
    document.head.appendChild(s);
  }));
  return chunks.get(key).then(c => c[id]);
}
const api = STATIC ? {
  index: async () => B.data,
  findings: async () => B.findings || {state: "none"},
  cycle: id => chunk("c", id), trace: id => chunk("t", id),
  img: p => B.run + "/" + p, thumb: p => B.run + "/" + p,
} : {
  index: () => getJSON("api/index"),
  findings: again => getJSON("api/findings" + (again ? "?refresh=1" : "")),
  since: n => getJSON("api/since?n=" + n),
  cycle: id => getJSON("api/cycle/" + encodeURIComponent(id)),
  trace: id => getJSON("api/trace/" + encodeURIComponent(id)),
  img: p => "run/" + p, thumb: p => "thumb/" + p + "?w=128",
};
function detail(id) {
  if (!S.details.has(id)) S.details.set(id, api.cycle(id).catch(e => { S.details.delete(id); throw e; }));
  return S.details.get(id);
}

// --- the index ------------------------------------------------------------------------------------------------
function ingest(ix) {
  for (let i = 0; i < ix.n; i++) {
    const row = S.n++, fid = ix.fills[ix.fill[i]];
    let fi = S.fillIx.get(fid);
    if (fi === undefined) { fi = S.fills.length; S.fillIx.set(fid, fi); S.fills.push({id: fid, pos: ix.pos[i], rows: []}); }
    S.id.push(ix.id[i]); S.index.push(ix.index[i]); S.pos.push(ix.pos[i]); S.fill.push(fi);
    S.dump.push(ix.dump[i]); S.valid.push(ix.valid[i]); S.bucket.push(ix.bucket_g[i]);
    S.rowOf.set(ix.id[i], row);
    if (ix.reasons[i] !== undefined) S.reason[row] = ix.reasons[i];
    const rows = S.fills[fi].rows;
    rows.push(row);
    if (rows.length > 1 && S.dump[rows[rows.length - 2]] > S.dump[row]) rows.sort((a, b) => S.dump[a] - S.dump[b]);
  }
  const sel = $("#fpos"), have = new Set([...sel.options].map(o => o.value));
  [...new Set(ix.pos)].sort((a, b) => a - b).forEach(p => {
    if (!have.has(String(p))) sel.insertAdjacentHTML("beforeend", `<option value="${p}">${p}</option>`);
  });
}
function head(h) {
  S.head = h;
  $("#run").textContent = h.run_id; document.title = "browse " + h.run_id;
  $("#status").textContent = h.status + (h.stop_reason ? " (" + h.stop_reason + ")" : "");
  $("#counts").textContent = S.n + " cycles, " + S.fills.length + " fills";
  $("#live").classList.toggle("off", STATIC || h.status !== "running");
}

// --- filters and the list -----------------------------------------------------------------------------------
const F = {pos: "", valid: "", find: "", q: ""};
function findingsOf(row) {
  const own = S.findings?.by_cycle?.[S.id[row]] || [], fill = S.findings?.by_fill?.[S.fills[S.fill[row]].id];
  return fill ? own.concat(fill.map(f => [f[0], f[1], "fill: " + f[2]])) : own;
}
function matches(row) {
  if (F.pos && S.pos[row] !== +F.pos) return false;
  if (F.valid && S.valid[row] !== +F.valid) return false;
  if (F.find) {
    const fs = findingsOf(row);
    if (F.find === "any" ? !fs.length : F.find.startsWith("sev:") ? !fs.some(f => f[0] === F.find.slice(4))
        : !fs.some(f => f[1] === F.find.slice(6))) return false;
  }
  if (F.q && !S.id[row].includes(F.q) && !S.fills[S.fill[row]].id.includes(F.q)) return false;
  return true;
}
function applyFilters() {
  const rows = [];
  for (let r = 0; r < S.n; r++) if (matches(r)) rows.push(r);
  if (S.mode === "cycles") S.visible = rows;
  else { const seen = new Set(); S.visible = []; for (const r of rows) if (!seen.has(S.fill[r])) { seen.add(S.fill[r]); S.visible.push(S.fill[r]); } }
  $("#shown").textContent = `showing ${S.visible.length} of ${S.mode === "cycles" ? S.n + " cycles" : S.fills.length + " fills"}`;
  $("#spacer").style.height = S.visible.length * ROW_H + "px";
  renderList();
}
function badge(fs) {
  if (!fs.length) return "";
  const worst = SEV.find(s => fs.some(f => f[0] === s)) || "info";
  return `<span class="badge ${worst}" title="${fs.length} finding(s)">${fs.length}</span>`;
}
function rowHTML(i, item) {
  const top = i * ROW_H;
  if (S.mode === "cycles") {
    const r = item, sel = S.cur && S.cur.row === r ? " sel" : "";
    const v = S.valid[r] ? "" : ` <span class="inv" title="${esc(S.reason[r])}">invalid</span>`;
    const b = S.bucket[r] == null ? "" : ` ${S.bucket[r].toFixed(0)} g`;
    return `<div class="row${sel}" data-row="${r}" style="top:${top}px">#${S.index[r]} <code>${esc(S.id[r])}</code> ` +
           `p${S.pos[r]} fill ${esc(S.fills[S.fill[r]].id)} d${S.dump[r]}${b}${v} ${badge(findingsOf(r))}</div>`;
  }
  const f = S.fills[item], sel = S.cur && S.cur.fi === item ? " sel" : "";
  const inv = f.rows.filter(r => !S.valid[r]).length;
  const fs = f.rows.flatMap(r => S.findings?.by_cycle?.[S.id[r]] || []).concat(S.findings?.by_fill?.[f.id] || []);
  return `<div class="row${sel}" data-fill="${item}" style="top:${top}px">fill <code>${esc(f.id)}</code> p${f.pos} ` +
         `${f.rows.length} dumps${inv ? ` <span class="inv">${inv} invalid</span>` : ""} ${badge(fs)}</div>`;
}
function renderList() {
  const el = $("#list"), n = S.visible.length;
  const first = Math.max(0, Math.floor(el.scrollTop / ROW_H) - 5);
  const last = Math.min(n, first + Math.ceil((el.clientHeight || 800) / ROW_H) + 10);
  let html = "";
  for (let i = first; i < last; i++) html += rowHTML(i, S.visible[i]);
  $("#spacer").innerHTML = html;
}

// --- a fill's states ------------------------------------------------------------------------------------------
function states(fi) {
  const rows = S.fills[fi].rows, out = [];
  if (rows.length && S.dump[rows[0]] === 1) out.push({row: rows[0], phase: "before"});
  for (const r of rows) out.push({row: r, phase: "after"});
  return out;
}
function stateLabel(st) { return st.phase === "before" ? "the empty box at tare (before dump 1)" : "after dump " + S.dump[st.row]; }
function stateOf(row) { return states(S.fill[row]).findIndex(s => s.row === row && s.phase === "after"); }
function photo(im) {
  const roi = im.roi ? `<svg viewBox="0 0 ${im.width} ${im.height}" preserveAspectRatio="none"><polygon points="${im.roi.map(p => p.join(",")).join(" ")}"/></svg>` : "";
  return `<figure><div class="ph" style="aspect-ratio:${im.width || 4}/${im.height || 3}"><img src="${esc(api.img(im.path))}" alt="${esc(im.view)}" data-path="${esc(im.path)}">${roi}</div>` +
         `<figcaption>${esc(im.view)}: ${esc(im.path)}${im.roi ? "" : " (box outline: not in view)"}</figcaption></figure>`;
}
function preload(fi, k) {
  const st = states(fi)[k];
  if (!st) return;
  detail(S.id[st.row]).then(d => d.images.filter(im => im.phase === st.phase).forEach(im => { new Image().src = api.img(im.path); })).catch(() => {});
}
async function show(fi, k, scroll) {
  const sts = states(fi);
  if (!sts.length) return;
  k = Math.max(0, Math.min(sts.length - 1, k));
  const st = sts[k], token = ++S.token;
  S.cur = {fi, k, row: st.row};
  document.body.dataset.showing = S.fills[fi].id + "/" + k;
  $("#slider").max = sts.length - 1; $("#slider").value = k;
  $("#title").textContent = `fill ${S.fills[fi].id} (position ${S.fills[fi].pos}): ${stateLabel(st)}`;
  $("#stateinfo").textContent = `state ${k} of ${sts.length - 1}`;
  $("#prev").disabled = k === 0; $("#next").disabled = k === sts.length - 1;
  history.replaceState(null, "", "#fill=" + encodeURIComponent(S.fills[fi].id) + "&state=" + k);
  renderList();
  if (scroll) scrollToCurrent();
  const d = await detail(S.id[st.row]);
  if (token !== S.token) return;
  const ims = d.images.filter(im => im.phase === st.phase).sort((a, b) => a.view < b.view ? -1 : 1);
  $("#views").innerHTML = ims.map(photo).join("") || "<p class='muted'>no photographs of this state</p>";
  facts(d, st);
  preload(fi, k + 1); preload(fi, k - 1);
  strip(fi, token);
  $("#trace").innerHTML = "<p class='muted'>loading the load trace…</p>";
  api.trace(S.id[st.row]).then(t => {
    if (t.error) throw new Error(t.error);
    if (token === S.token) $("#trace").innerHTML = traceSVG(t, st);
  })
    .catch(e => { if (token === S.token) $("#trace").textContent = "load trace unavailable: " + e.message; });
}
function step(dk) { if (S.cur) show(S.cur.fi, S.cur.k + dk, true); }
function scrollToCurrent() {
  const i = S.mode === "cycles" ? S.visible.indexOf(S.cur.row) : S.visible.indexOf(S.cur.fi);
  if (i < 0) return;
  const el = $("#list"), y = i * ROW_H;
  if (y < el.scrollTop || y > el.scrollTop + el.clientHeight - ROW_H) el.scrollTop = y - el.clientHeight / 2;
  renderList();
}
async function strip(fi, token) {
  const sts = states(fi);
  const ds = await Promise.all(sts.map(st => detail(S.id[st.row]).catch(() => null)));
  if (token !== S.token) return;
  $("#strip").innerHTML = sts.map((st, k) => {
    const ims = ds[k] ? ds[k].images.filter(im => im.phase === st.phase) : [];
    const im = ims.find(x => x.view === "overhead") || ims[0];
    const sel = k === S.cur.k ? " sel" : "";
    return `<figure class="${sel}" data-k="${k}" title="${esc(stateLabel(st))}">` +
           (im ? `<img src="${esc(api.thumb(im.path))}" alt="state ${k}">` : "<span class='muted'>none</span>") +
           `<figcaption>${k}</figcaption></figure>`;
  }).join("");
  document.body.dataset.shown = S.fills[fi].id + "/" + S.cur.k;  // the state is drawn, filmstrip included
}
const num = (v, d = 4) => v == null ? "–" : Array.isArray(v) ? v.map(x => num(x, d)).join(", ") : typeof v === "number" ? v.toFixed(d) : esc(v);
function facts(d, st) {
  const r = d.record, fs = findingsOf(S.rowOf.get(r.cycle_id));
  const before = d.state_before ? `${esc(d.state_before.cycle_id)} (${d.state_before.phase})` : "not committed";
  const rows = [["cycle", `<code>${esc(r.cycle_id)}</code> #${r.index}`], ["shown", esc(stateLabel(st))],
    ["position", r.position_id + " (commanded " + num(r.commanded_xy_m, 3) + " m)"],
    ["fill, dump", esc(r.fill_id) + ", " + r.dump_index], ["session, worker", r.session + ", " + r.worker],
    ["valid", r.valid ? "yes" : `<span class="defect">no: ${esc((r.invalid_reasons || []).join(", "))}</span>`],
    ["bucket mass", num(r.bucket_mass_kg) + " kg"], ["box mass before, after", num(r.box_mass_before_kg) + ", " + num(r.box_mass_after_kg) + " kg"],
    ["loads after (kg)", num(r.loads_after_kg)], ["CoG after (m)", num(r.cog_after_m)], ["zero line (kg)", num(r.zero_kg)],
    ["hold", num((r.timings_s || {}).hold, 2) + " s"], ["state before the dump", before]];
  $("#facts").innerHTML = "<table>" + rows.map(([k, v]) => `<tr><th>${k}</th><td>${v}</td></tr>`).join("") + "</table>";
  $("#cfind").innerHTML = S.findings?.state === "done" || STATIC && S.findings?.by_cycle
    ? (fs.length ? "<b>findings</b><ul>" + fs.map(f => `<li class="${f[0]}"><b>${esc(f[1])}</b>: ${esc(f[2])}</li>`).join("") + "</ul>" : "<p class='muted'>no findings for this cycle</p>")
    : "<p class='muted'>findings: " + esc(S.findings?.state || "not audited") + "</p>";
}
function traceSVG(t, st) {
  const W = 520, H = 170, L = 40, BOT = 18;
  const vals = t.cells.flatMap(c => c.kg).concat([0]);
  const lo = Math.min(...vals), hi = Math.max(...vals), span = (hi - lo) || 1, dur = t.duration_s || 1;
  const x = v => (L + (W - L - 4) * v / dur).toFixed(1), y = v => (4 + (H - BOT - 8) * (hi - v) / span).toFixed(1);
  let s = `<svg width="${W}" height="${H}" viewBox="0 0 ${W} ${H}" role="img" aria-label="load trace">`;
  for (const [ph, w] of Object.entries(t.windows || {})) if (w) s += `<rect x="${x(w[0])}" y="4" width="${Math.max(1, x(w[1]) - x(w[0]))}" height="${H - BOT - 8}" fill="#ccc"><title>stable window ${ph}</title></rect>`;
  s += `<line x1="${L}" x2="${W - 4}" y1="${y(0)}" y2="${y(0)}" stroke="#888" stroke-dasharray="3 2"/>`;
  t.cells.forEach((c, k) => { s += `<polyline fill="none" stroke="${COLOURS[k % 4]}" stroke-width="1" points="${c.t.map((v, i) => x(v) + "," + y(c.kg[i])).join(" ")}"><title>cell ${k + 1}</title></polyline>`; });
  s += `<text x="${L - 4}" y="12" font-size="10" text-anchor="end">${hi.toFixed(2)}</text><text x="${L - 4}" y="${H - BOT}" font-size="10" text-anchor="end">${lo.toFixed(2)}</text>`;
  s += `<text x="${L}" y="${H - 4}" font-size="10">0 s</text><text x="${W - 4}" y="${H - 4}" font-size="10" text-anchor="end">${dur.toFixed(1)} s</text></svg>`;
  return `<b>load trace</b> <span class="muted">per cell, tared (kg); grey: stable windows; ${t.samples} samples${t.overload ? ", <span class='defect'>overload</span>" : ""}</span><br>` + s;
}

// --- findings and the live view ----------------------------------------------------------------------------------
async function loadFindings(again) {
  try { S.findings = await api.findings(again); } catch (e) { $("#auditstate").textContent = "audit: " + e.message; return; }
  const f = S.findings;
  if (f.state === "running" || f.state === "idle") {
    $("#auditstate").textContent = "audit running…";
    setTimeout(loadFindings, 1500);
    return;
  }
  if (f.state === "failed") { $("#auditstate").textContent = "audit failed: " + (f.error || ""); return; }
  if (!f.by_cycle) { $("#auditstate").textContent = "not audited"; return; }
  const c = f.counts || {};
  const live = S.head.status === "running" ? " (the run is being written: it is audited again when it stops)" : "";
  $("#auditstate").innerHTML = `audit of ${f.cycles} cycles: <span class="${c.defect ? "defect" : ""}">${c.defect} defects</span>, ${c.warning} warnings, ${c.info} notes${live}` +
    (STATIC ? "" : ` <button id="reaudit">audit again</button>`);
  if (!STATIC) $("#reaudit").onclick = () => loadFindings(true);
  const sel = $("#ffind"), keep = sel.value;
  sel.innerHTML = `<option value="">with or without findings</option><option value="any">any finding</option>` +
    SEV.map(s => `<option value="sev:${s}">${s}s</option>`).join("") +
    Object.entries(f.checks || {}).sort().map(([k, n]) => `<option value="check:${esc(k)}">${esc(k)} (${n})</option>`).join("");
  sel.value = keep;
  applyFilters();
  if (S.cur) show(S.cur.fi, S.cur.k, false);
}
function showNewest() { if (S.n) { const r = S.n - 1; show(S.fill[r], stateOf(r), true); } }
async function poll() {
  let wait = 5000;
  try {
    const d = await api.since(S.n);
    if (d.index.n) { ingest(d.index); applyFilters(); if ($("#follow").checked) showNewest(); }
    const stopped = S.head.status === "running" && d.head.status !== "running";
    head(d.head);
    if (stopped && S.findings && S.findings.state === "done") loadFindings(true);
    if (d.head.status === "running") wait = 1000;
  } catch (e) { $("#status").textContent = "server not reachable"; }
  setTimeout(poll, wait);
}

// --- start ----------------------------------------------------------------------------------------------------
async function main() {
  const d = await api.index();
  ingest(d.index); head(d.head);
  applyFilters();
  performance.mark("list-ready");
  document.body.dataset.ready = "list";
  requestAnimationFrame(() => requestAnimationFrame(() => performance.mark("list-painted")));  // after its paint
  $("#list").addEventListener("scroll", renderList);
  $("#spacer").addEventListener("click", e => {
    const el = e.target.closest(".row"); if (!el) return;
    if (el.dataset.row !== undefined) { const r = +el.dataset.row; show(S.fill[r], stateOf(r), false); }
    else show(+el.dataset.fill, 0, false);
  });
  document.querySelectorAll(".tabs button").forEach(b => b.onclick = () => {
    document.querySelectorAll(".tabs button").forEach(x => x.classList.toggle("on", x === b));
    S.mode = b.dataset.mode; applyFilters();
  });
  $("#fpos").onchange = e => { F.pos = e.target.value; applyFilters(); };
  $("#fvalid").onchange = e => { F.valid = e.target.value; applyFilters(); };
  $("#ffind").onchange = e => { F.find = e.target.value; applyFilters(); };
  $("#fq").oninput = e => { F.q = e.target.value.trim(); applyFilters(); };
  $("#prev").onclick = () => step(-1); $("#next").onclick = () => step(1);
  $("#slider").oninput = e => S.cur && show(S.cur.fi, +e.target.value, true);
  $("#strip").addEventListener("click", e => { const f = e.target.closest("figure"); if (f && S.cur) show(S.cur.fi, +f.dataset.k, true); });
  document.addEventListener("keydown", e => {
    if (e.target.matches("input,select,textarea")) return;
    if (e.key === "ArrowLeft") step(-1); else if (e.key === "ArrowRight") step(1);
  });
  $("#follow").checked = !STATIC && d.head.status === "running";
  $("#follow").disabled = STATIC;
  const h = new URLSearchParams(location.hash.slice(1)), fi = S.fillIx.get(h.get("fill"));
  if (fi !== undefined) show(fi, +(h.get("state") || 0), true);
  else if ($("#follow").checked) showNewest();
  else if (S.n) show(S.fill[0], 0, false);
  loadFindings(false);
  if (!STATIC) setTimeout(poll, 1000);
}
main().catch(e => { $("#status").textContent = "cannot load the run: " + e.message; throw e; });
"""


def page_html(mode: str = "server", head_scripts: str = "") -> str:
    """The page: `mode` "server" (data from the JSON endpoints) or "static" (from `head_scripts`, script tags of
    the data files written beside it)."""
    if mode not in ("server", "static"):
        raise ValueError(f"mode {mode!r}: 'server' or 'static'")
    return ("<!doctype html><html lang='en'><head><meta charset='utf-8'><title>browse</title>"
            "<meta name='viewport' content='width=device-width,initial-scale=1'><link rel='icon' href='data:,'>"
            f"<style>{CSS}</style><script>window.BROWSE = {{mode: '{mode}'}};</script>{head_scripts}</head>"
            f"<body>{BODY}<script>{SCRIPT}</script></body></html>\n")
