"use strict";
// The emqa page: upload a tour in resumable chunks, watch the memory being built, ask questions,
// see the answer on the map and on the frames. Talks only to the documented HTTP API.

// storage/conventions.py CATEGORIES, in order (tests/service/test_web.py checks they agree).
const CATEGORIES = ["shelving", "drawers", "bed", "cushion", "fireplace", "sofa", "table",
  "chair", "cabinet", "plant", "counter", "sink", "lamp", "tv", "fridge", "oven",
  "washing_machine", "toilet", "bathtub", "shower", "piano", "mirror", "picture", "rug",
  "radiator", "computer", "door", "window", "bin", "clock"];
// "how many ...?" of a category: its words and the regular plural
const plural = (c) => { const w = c.replace("_", " "); return /(s|sh|ch)$/.test(w) ? w : `${w}s`; };
const CHUNK_BYTES = 4 << 20;
const ANSWER_RGBA = [255, 40, 40, 170];
const $ = (id) => document.getElementById(id);
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
const mb = (n) => (n / 1048576).toFixed(1);

let current = null;   // the selected tour's id
let pollTimer = null;
let mapFrames = -1;   // frames in memory when the map shown was drawn

// --- the API ---------------------------------------------------------------------------------
function withKey(headers = {}) {
  const key = sessionStorage.getItem("emqa-key");
  return key ? { ...headers, Authorization: `Bearer ${key}` } : headers;
}

async function api(path, opts = {}) {
  const res = await fetch(path, { ...opts, headers: withKey(opts.headers) });
  if (!res.ok) {
    let message = `${res.status} ${res.statusText}`;
    try {
      const body = await res.json();
      if (body.message) message = `${res.status} ${body.error}: ${body.message}`;
    } catch (_) { /* not JSON: keep the status line */ }
    const err = new Error(message);
    err.status = res.status;
    throw err;
  }
  return res;
}
const json = async (path, opts) => (await api(path, opts)).json();

function showError(e) {
  $("error").textContent = e.message || String(e);
  $("error").hidden = false;
}
function clearError() { $("error").hidden = true; }

// --- upload ----------------------------------------------------------------------------------
async function upload(file) {
  clearError();
  const bar = $("upload-progress"), status = $("upload-status");
  if (!file.size) throw new Error(`${file.name} is empty`);
  bar.hidden = false;
  bar.value = 0;
  if (/\.zip$/i.test(file.name)) {  // a zipped TUM RGB-D sequence: imported by the server
    const tour = await uploadZip(file, (done) => {
      bar.value = done / file.size;
      status.textContent = done < file.size ? `${file.name}: ${mb(done)} of ${mb(file.size)} MB sent`
        : `${file.name}: importing the TUM sequence…`;
    });
    status.textContent = `${file.name}: imported ${tour.frames} frames; the memory is being built`;
    await loadTours();
    await select(tour.id);
    return;
  }
  status.textContent = `creating a tour for ${file.name}…`;
  const tour = await json("/tours", {
    method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ name: file.name.slice(0, 200) }),
  });
  try {
    await sendPart(tour.id, 1, file, (done) => {
      bar.value = done / file.size;
      status.textContent = `${file.name}: ${mb(done)} of ${mb(file.size)} MB sent`;
    });
  } catch (e) {
    api(`/tours/${tour.id}`, { method: "DELETE" }).catch(() => {});  // leave nothing half made
    bar.hidden = true;
    status.textContent = "";
    throw e;
  }
  status.textContent = `${file.name}: stored; the memory is being built`;
  await loadTours();
  await select(tour.id);
}

// One request (XMLHttpRequest, for the upload progress); the server imports the sequence with
// the paper's preprocessing (every 10th frame, blur and association checks).
function uploadZip(file, progress) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open("POST", "/tours");
    for (const [k, v] of Object.entries(withKey({ "Content-Type": "application/zip" }))) {
      xhr.setRequestHeader(k, v);
    }
    xhr.upload.onprogress = (e) => progress(e.loaded);
    xhr.onload = () => {
      let body = null;
      try { body = JSON.parse(xhr.responseText); } catch (_) { /* not JSON */ }
      if (xhr.status === 201 && body) resolve(body);
      else {
        const err = new Error(body && body.message ? `${xhr.status} ${body.error}: ${body.message}`
          : `${xhr.status} ${xhr.statusText}`);
        err.status = xhr.status;
        reject(err);
      }
    };
    xhr.onerror = () => reject(new Error("the upload failed (connection lost)"));
    xhr.send(file);
  });
}

// Resumable: each chunk starts where the server says it holds; a lost connection is retried
// from the server's offset.
async function sendPart(id, part, file, progress) {
  const url = `/tours/${id}/uploads/${part}`;
  let offset = 0, failures = 0;
  for (;;) {
    try {
      const st = await json(url, {
        method: "PATCH",
        headers: { "Content-Type": "application/offset+octet-stream",
                   "Upload-Offset": String(offset), "Upload-Length": String(file.size) },
        body: file.slice(offset, Math.min(offset + CHUNK_BYTES, file.size)),
      });
      offset = st.offset;
      failures = 0;
      progress(offset);
      if (st.complete) return st;
    } catch (e) {
      if (e.status && e.status !== 409 && e.status < 500) throw e;  // the API refused it
      if (++failures > 5) throw e;
      await sleep(500 * failures);
      const st = await json(url);
      if (st.complete) return st;
      offset = st.offset;
    }
  }
}

// --- tours -----------------------------------------------------------------------------------
async function loadTours() {
  const page = await json("/tours?limit=100");
  const ul = $("tours");
  ul.replaceChildren();
  for (const t of page.tours.slice().reverse()) {
    const li = document.createElement("li");
    li.dataset.id = t.id;
    li.classList.toggle("selected", t.id === current);
    const name = document.createElement("span");
    name.textContent = t.name || t.id;
    const badge = document.createElement("span");
    badge.className = `badge ${t.status}`;
    badge.textContent = `${t.status} · ${t.frames}`;
    li.append(name, badge);
    li.onclick = () => select(t.id).catch(showError);
    ul.append(li);
  }
}

async function select(id) {
  current = id;
  mapFrames = -1;
  clearError();
  for (const li of $("tours").children) li.classList.toggle("selected", li.dataset.id === id);
  $("tour").hidden = false;
  $("answer").hidden = true;
  $("map").removeAttribute("src");
  clearCanvas($("overlay"));
  await refreshTour();
}

async function refreshTour() {
  clearTimeout(pollTimer);
  const id = current;
  const t = await json(`/tours/${id}`);
  if (id !== current) return;
  $("tour-title").textContent = t.name || t.id;
  const status = $("tour-status");
  status.textContent = `${t.status}: ${t.frames_in_memory} of ${t.frames} frames in memory` +
    (t.last_error ? ` (${t.last_error})` : "");
  const bar = $("ingest-progress");
  bar.hidden = t.status === "ready" || t.frames === 0;
  bar.value = t.frames ? t.frames_in_memory / t.frames : 0;
  $("ask-button").disabled = t.frames_in_memory === 0;
  document.body.dataset.tourStatus = t.status;
  if (t.frames_in_memory > 0 && t.frames_in_memory !== mapFrames) {
    await showMap(id, t.frames_in_memory);
  }
  if (t.status === "ingesting" || t.ingest.running) {
    pollTimer = setTimeout(() => refreshTour().catch(showError), 1000);
  } else {
    loadTours().catch(showError);
  }
}

async function showMap(id, frames) {
  const blob = await (await api(`/tours/${id}/map.png?path=true`)).blob();
  const img = $("map");
  await new Promise((resolve, reject) => {
    img.onload = resolve;
    img.onerror = () => reject(new Error("the map image did not load"));
    img.src = URL.createObjectURL(blob);
  });
  mapFrames = frames;
  placeOverlay();
}

// The overlay covers the map part of the image (the legend is to its right), cell for cell.
function placeOverlay() {
  const img = $("map"), ov = $("overlay");
  if (!img.naturalWidth || !ov.width) return;
  const k = img.clientWidth / img.naturalWidth;
  ov.style.width = `${ov.width * k}px`;
  ov.style.height = `${ov.height * k}px`;
}

// --- answers ---------------------------------------------------------------------------------
function loadImage(src) {
  return new Promise((resolve, reject) => {
    const im = new Image();
    im.onload = () => resolve(im);
    im.onerror = () => reject(new Error("an answer image did not decode"));
    im.src = src;
  });
}

function clearCanvas(c) { c.getContext("2d").clearRect(0, 0, c.width, c.height); }

// A 0/255 PNG mask as a tinted, transparent layer; flipY for top-down masks (their row 0 is
// the map's southern edge, the map image has north up). Returns the number of mask pixels.
async function maskLayer(canvas, pngBase64, flipY) {
  const im = await loadImage(`data:image/png;base64,${pngBase64}`);
  canvas.width = im.width;
  canvas.height = im.height;
  const g = canvas.getContext("2d");
  g.save();
  if (flipY) { g.translate(0, im.height); g.scale(1, -1); }
  g.drawImage(im, 0, 0);
  g.restore();
  const px = g.getImageData(0, 0, im.width, im.height);
  let n = 0;
  for (let i = 0; i < px.data.length; i += 4) {
    const on = px.data[i] > 127;
    n += on;
    px.data.set(on ? ANSWER_RGBA : [0, 0, 0, 0], i);
  }
  g.putImageData(px, 0, 0);
  return n;
}

const seenText = (s) => (s ? `frame ${s.index}` +
  (s.stamp_ns != null ? ` (${(s.stamp_ns / 1e9).toFixed(1)} s)` : "") : "–");

// The count, the times or the objects of an answer, in words ("" for a plain where-question).
function answerDetail(a) {
  if (a.count) {
    const c = a.count;
    return `${c.count} counted (regions of at least ${c.min_area_m2.toFixed(2)} m²)` +
      (c.instances.length ? ": " + c.instances.map((r, k) => `#${k + 1} at ` +
        `${r.centroid_m[0].toFixed(2)}, ${r.centroid_m[1].toFixed(2)} m`).join("; ") : "");
  }
  if (a.when) {
    const w = a.when;
    if (!w.answer) return "not seen in any frame";
    const spans = w.spans.map((s) => (s.first.index === s.last.index ? seenText(s.first)
      : `${seenText(s.first)} to ${seenText(s.last)}`)).join("; ");
    return `${a.parsed.type === "first" ? "first" : "last"} seen at ${seenText(w.answer)}; ` +
      `seen in ${spans}` + (w.frame_step > 1 ? ` (to ${w.frame_step} frames)` : "");
  }
  const rooms = a.rooms ? roomDetail(a) : "";
  if (a.objects) {
    return a.objects.map((o) => `${o.category}: ${o.instances.length} region(s)`).join("; ") +
      (rooms ? `; ${rooms}` : "");
  }
  return rooms;
}

const ROOM_REASONS = {
  no_rooms: () => "no room in the map yet",
  room_type_not_found: (r) => `no ${r.room.replace("_", " ")} in the map` +
    (r.found_types.length ? ` (it has: ${r.found_types.join(", ").replaceAll("_", " ")})` : ""),
  object_not_found: () => "the object was not found, so it is in no room",
  outside_rooms: () => "the answer lies in none of the map's rooms",
};

// The rooms of an answer, in words: which room an object is in, what a room holds, or the room
// a where-question was narrowed to.
function roomDetail(a) {
  const r = a.rooms;
  if (r.reason) return (ROOM_REASONS[r.reason] || (() => r.reason))(r);
  const share = (x) => (x.share != null ? ` (${Math.round(100 * x.share)}%)` : "");
  const names = r.rooms.map((x) => `${x.name}${share(x)}, ${x.area_m2.toFixed(1)} m²`);
  if (a.kind === "room_of") {
    return `in ${names.join("; ")}` +
      (r.contents.length ? `; that room holds ${r.contents.join(", ")}` : "");
  }
  if (a.kind === "room_contents") {
    return `${names.join("; ")}: ${r.contents.length ? r.contents.join(", ") : "nothing decoded"}`;
  }
  return `only in ${names.join("; ")}`;
}

async function ask(question) {
  clearError();
  const id = current;
  $("ask-button").disabled = true;
  try {
    const a = await json(`/tours/${id}/ask`, {
      method: "POST", headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ question, output: "egocentric" }),
    });
    if (id !== current) return;
    if (a.frames_in_memory !== mapFrames) await showMap(id, a.frames_in_memory);
    let cells = await maskLayer($("overlay"), a.topdown.png_base64, true);
    if (a.objects && a.objects.length > 1) {  // several objects: every one's mask
      const g = $("overlay").getContext("2d");
      for (const o of a.objects.slice(1)) {
        const layer = document.createElement("canvas");
        await maskLayer(layer, o.topdown.png_base64, true);
        g.drawImage(layer, 0, 0);
      }
      const d = g.getImageData(0, 0, $("overlay").width, $("overlay").height).data;
      cells = 0;
      for (let i = 3; i < d.length; i += 4) cells += d[i] > 0;
    }
    placeOverlay();
    $("answer").dataset.cells = String(cells);
    const what = (a.categories && a.categories.length ? a.categories : [a.parsed.category])
      .join(" and the ");
    $("answer-title").textContent = `${a.kind || "where"} (${a.parsed.type}) question about ` +
      `the ${what}: ${a.instances.length} region(s), ${cells} cells, ` +
      `${a.elapsed_ms.toFixed(0)} ms`;
    $("answer-detail").textContent = answerDetail(a);
    const body = $("instances").tBodies[0];
    body.replaceChildren();
    a.instances.forEach((r, k) => {
      const tr = body.insertRow();
      for (const text of [k + 1, `${r.centroid_m[0].toFixed(2)}, ${r.centroid_m[1].toFixed(2)}`,
        r.area_m2.toFixed(2), seenText(r.first_seen), seenText(r.last_seen)]) {
        tr.insertCell().textContent = String(text);
      }
    });
    await showThumbs(id, a.egocentric || []);
    $("answer").hidden = false;
  } finally {
    $("ask-button").disabled = false;
  }
}

async function showThumbs(id, masks) {
  const box = $("thumbs");
  box.replaceChildren();
  for (const m of masks) {
    const blob = await (await api(`/tours/${id}/frames/${m.frame.index}.jpg`)).blob();
    const frame = await loadImage(URL.createObjectURL(blob));
    const layer = document.createElement("canvas");
    await maskLayer(layer, m.png_base64, false);
    const c = document.createElement("canvas");
    c.width = frame.width;
    c.height = frame.height;
    const g = c.getContext("2d");
    g.drawImage(frame, 0, 0);
    g.drawImage(layer, 0, 0, c.width, c.height);
    const fig = document.createElement("figure");
    const cap = document.createElement("figcaption");
    cap.textContent = seenText(m.frame);
    fig.append(c, cap);
    fig.onclick = () => openFrame(c);
    box.append(fig);
  }
  box.dataset.count = String(masks.length);
}

function openFrame(source) {
  const big = $("big");
  big.width = source.width;
  big.height = source.height;
  big.getContext("2d").drawImage(source, 0, 0);
  big.style.width = `${Math.min(window.innerWidth * 0.9, source.width * 3)}px`;
  $("lightbox").hidden = false;
}

// The export carries the key like every call, so it is fetched, then saved from a blob URL.
async function exportTour(id) {
  $("export").disabled = true;
  try {
    const blob = await (await api(`/tours/${id}/export.mcap`)).blob();
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = `${id}-emqa.mcap`;
    a.click();
    URL.revokeObjectURL(a.href);
  } finally {
    $("export").disabled = false;
  }
}

// --- wiring ----------------------------------------------------------------------------------
function init() {
  const key = $("api-key");
  key.value = sessionStorage.getItem("emqa-key") || "";
  key.onchange = () => {
    if (key.value) sessionStorage.setItem("emqa-key", key.value);
    else sessionStorage.removeItem("emqa-key");
    loadTours().catch(showError);
  };
  const list = $("suggestions");
  for (const c of CATEGORIES) {
    for (const q of [`where did you see the ${c}?`, `where did you first see the ${c}?`,
      `where did you last see the ${c}?`, `how many ${plural(c)} did you see?`,
      `when did you last see the ${c}?`]) {
      const o = document.createElement("option");
      o.value = q;
      list.append(o);
    }
  }
  const drop = $("drop");
  const take = (files) => { if (files && files[0]) upload(files[0]).catch(showError); };
  $("file").onchange = (e) => { take(e.target.files); e.target.value = ""; };
  drop.ondragover = (e) => { e.preventDefault(); drop.classList.add("over"); };
  drop.ondragleave = () => drop.classList.remove("over");
  drop.ondrop = (e) => { e.preventDefault(); drop.classList.remove("over"); take(e.dataTransfer.files); };
  $("refresh").onclick = () => loadTours().catch(showError);
  $("export").onclick = () => exportTour(current).catch(showError);
  $("ask").onsubmit = (e) => { e.preventDefault(); ask($("question").value).catch(showError); };
  $("lightbox").onclick = () => { $("lightbox").hidden = true; };
  window.onresize = placeOverlay;
  loadTours().catch(showError);
}

init();
