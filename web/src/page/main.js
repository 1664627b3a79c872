// The meeting page: the layout of every speaker's delegate, drawn with WebGL2 from the frames
// the Meeting (meeting.js) decodes, with the held marking and a small stats overlay.
//
// Open it as /meet/?tenant=<t>&room=<r> on the service's HTTPS edge and give a tenant key (the
// form asks; `#key=<key>` in the address fills it without sending it to the server).

import { Delegate, posed } from "../delegate.js";
import { Renderer } from "../gl.js";
import { CANVAS, layoutCells, renderDownscale } from "../layout.js";
import { Meeting } from "../meeting.js";

const canvas = document.getElementById("meeting");
const stage = document.getElementById("stage");
const statsBox = document.getElementById("stats");
const statusLine = document.getElementById("status");
const STATS_WINDOW_MS = 2000;

const query = new URLSearchParams(location.search);
const fragment = new URLSearchParams(location.hash.slice(1));

/** Per-speaker drawing state: the Delegate, its GPU objects, its tile and last parameters. */
class Tile {
  constructor(name) {
    this.name = name;
    this.delegate = null;
    this.gpu = null;
    this.cell = null;
    this.item = null;
    this.element = document.createElement("div");
    this.element.className = "tile";
    this.label = document.createElement("span");
    this.label.className = "name";
    this.element.append(this.label);
    stage.append(this.element);
    this.times = { texture: [], render: [] };
  }
}

class Page {
  constructor(meeting) {
    this.meeting = meeting;
    this.renderer = new Renderer(canvas);
    this.tiles = new Map();
    this.presented = []; // [ms, speaker, glassToGlassMs]
    this.shownSequences = new Map();
    this.samples = []; // [speaker, glass-to-glass ms] of every frame presented (bounded)
    this.reads = []; // readTile() requests, answered in the next animation frame that draws
    this.redraw = true;
    // Where an animation frame's time goes: the interval between them, the CPU side of the
    // drawing (geometry, texture, WebGL calls) and gl.finish (the rasteriser).
    this.rafIntervals = [];
    this.drawMs = [];
    this.finishMs = [];
    meeting.onModel = async (speaker) => this.build(speaker);
    meeting.onSpeakers = () => this.relayout();
    this.renderer.clear();
    requestAnimationFrame((t) => this.frame(t));
  }

  downscaleFor(n, model) {
    const camera = model.manifest.camera;
    return renderDownscale(n, { source: [camera.width, camera.height], canvas: CANVAS });
  }

  build(speaker) {
    const n = Math.max(this.meeting.present.size, this.meeting.speakers.size, 1);
    const tile = this.tiles.get(speaker.name) ?? new Tile(speaker.name);
    this.tiles.set(speaker.name, tile);
    this.place(tile, speaker.model, this.downscaleFor(n, speaker.model));
    speaker.renderer = tile;
  }

  place(tile, model, downscale) {
    if (tile.delegate && tile.delegate.downscale === downscale && tile.delegate.model === model) return;
    if (tile.gpu) this.renderer.release(tile.gpu);
    tile.delegate = new Delegate(model, { downscale });
    tile.gpu = this.renderer.prepare(tile.delegate, model.manifest.camera);
    tile.textured = false;
    if (tile.item) this.update(tile);
    tile.fresh = true;
    this.redraw = true;
  }

  relayout() {
    const names = [...this.meeting.speakers.values()].filter((s) => s.model).map((s) => s.name).sort();
    for (const [name, tile] of this.tiles) {
      if (!names.includes(name)) {
        if (tile.gpu) this.renderer.release(tile.gpu);
        tile.element.remove();
        this.tiles.delete(name);
      }
    }
    if (!names.length) {
      this.renderer.clear();
      return;
    }
    const first = this.meeting.speakers.get(names[0]).model.manifest.camera;
    const cells = layoutCells(names.length, { canvas: CANVAS, tileAspect: first.width / first.height });
    this.renderer.clear();
    names.forEach((name, i) => {
      const speaker = this.meeting.speakers.get(name);
      const tile = this.tiles.get(name);
      this.place(tile, speaker.model, this.downscaleFor(names.length, speaker.model));
      tile.cell = cells[i];
      Object.assign(tile.element.style, {
        left: `${tile.cell.x}px`,
        top: `${tile.cell.y}px`,
        width: `${tile.cell.width}px`,
        height: `${tile.cell.height}px`,
      });
    });
    this.redraw = true;
  }

  /** A tile's new frame: its camera-frame vertices and, when it changes, its texture. */
  update(tile) {
    const item = tile.item;
    const p = item.parameters;
    const t0 = performance.now();
    const positions = tile.delegate.shape(p.alpha);
    posed(positions, p.translation, p.rotation, tile.gpu.vertices);
    tile.texture = tile.gpu.varies || !tile.textured ? tile.delegate.texture(p.alpha) : null;
    tile.textured = true;
    keep(tile.times.texture, performance.now() - t0);
    const held = item.frame.confidence === 0;
    if (held !== tile.held) {
      // The DOM only when the marking changes (a style recalculation a frame costs the page).
      tile.held = held;
      tile.element.classList.toggle("held", held);
      tile.label.textContent = held ? `${tile.name} (held)` : tile.name;
    }
  }

  frame(now) {
    const entered = performance.now();
    if (this.lastFrameAt !== undefined) keep(this.rafIntervals, now - this.lastFrameAt);
    this.lastFrameAt = now;
    // Present no more often than the fastest speaker sends: every present of the canvas costs
    // the compositor the same (about 19 ms of a core for 1280 x 720 under --disable-gpu here),
    // and 16 speakers' frames, arriving at their own moments, had it presenting in every
    // animation frame (60 a second) instead of 25. Frames wait in their queues meanwhile.
    const soon = now - (this.presentedAt ?? -Infinity) < this.presentInterval();
    if (soon && !this.redraw && this.reads.length === 0) {
      requestAnimationFrame((t) => this.frame(t));
      return;
    }
    const frames = this.meeting.takeFrames();
    const drawn = [];
    for (const [name, item] of frames) {
      const tile = this.tiles.get(name);
      if (!tile) continue;
      tile.item = item;
      this.update(tile);
      tile.fresh = true;
      drawn.push([tile, item]);
    }
    // The drawing buffer is preserved: an animation frame draws the tiles with a new frame only
    // (all of them after a change of layout). Drawing every tile every time, on a buffer not
    // preserved, was slower here (make bench-browser, 16 speakers: 10-12 against 16-21 frames/s).
    const all = this.redraw;
    const any = drawn.length > 0 || all || this.reads.length > 0;
    if (any) {
      this.redraw = false;
      if (all) this.renderer.clear();
      for (const tile of this.tiles.values()) {
        if (!tile.item || !tile.cell || !(all || tile.fresh)) continue;
        const t1 = performance.now();
        const texture = tile.fresh ? tile.texture : null;
        this.renderer.draw(tile.gpu, tile.cell, tile.gpu.vertices, texture, tile.delegate.textureSize);
        tile.fresh = false;
        keep(tile.times.render, performance.now() - t1);
      }
      for (const { name, resolve } of this.reads.splice(0)) resolve(this.readNow(name));
    }
    const drawnAt = performance.now();
    if (any) this.presentedAt = now;
    if (any) {
      const t0 = performance.now();
      this.renderer.gl.finish();
      const finish = performance.now() - t0;
      keep(this.finishMs, finish);
      const at = Date.now();
      for (const [tile, item] of drawn) {
        const speaker = this.meeting.speakers.get(tile.name);
        if (!speaker) continue;
        speaker.stats.shown += 1;
        speaker.shown = item;
        // Kept past the speaker's leaving (for the tests): each shown frame's sequence number.
        const shown = this.shownSequences.get(tile.name) ?? [];
        shown.push(item.frame.sequence);
        if (shown.length > 20000) shown.shift();
        this.shownSequences.set(tile.name, shown);
        const glass = at - Number(item.frame.timestampUs / 1000n);
        this.presented.push([at, tile.name, glass, at - item.receivedMs]);
        this.samples.push([tile.name, glass]);
        if (this.samples.length > 50000) this.samples.shift();
        keep(tile.times.render, finish / Math.max(drawn.length, 1), true);
      }
    }
    keep(this.drawMs, drawnAt - entered);
    const cutoff = Date.now() - STATS_WINDOW_MS;
    while (this.presented.length && this.presented[0][0] < cutoff) this.presented.shift();
    if (now - (this.statsAt ?? 0) > 500) {
      this.statsAt = now;
      this.showStats();
    }
    requestAnimationFrame((t) => this.frame(t));
  }

  /** The shortest time between two presents (ms): four fifths of the shortest frame period
   * the speakers' streams declare (SPEC 6.2), so that each of their frames gets a present of
   * its own (0 before any frame). */
  presentInterval() {
    let fastest = Infinity;
    for (const tile of this.tiles.values()) {
      if (tile.item) fastest = Math.min(fastest, tile.item.frame.periodUs100 / 10);
    }
    return Number.isFinite(fastest) ? 0.8 * fastest : 0;
  }

  stats() {
    const perSpeaker = {};
    for (const [name, speaker] of this.meeting.speakers) {
      const shown = this.presented.filter((p) => p[1] === name);
      const tile = this.tiles.get(name);
      perSpeaker[name] = {
        ...speaker.stats,
        latencyMs: undefined,
        fps: shown.length / (STATS_WINDOW_MS / 1000),
        glassToGlassMs: median(shown.map((p) => p[2])),
        decodeMs: median(speaker.decodeMs ?? []),
        textureMs: tile ? median(tile.times.texture) : null,
        renderMs: tile ? median(tile.times.render) : null,
        modelFetchMs: speaker.fetchMs ?? null,
        modelCached: speaker.modelCached ?? null,
        lastError: speaker.lastError ?? null,
        sequence: speaker.shown?.frame.sequence ?? null,
      };
    }
    return {
      animationFrameMs: median(this.rafIntervals),
      drawMs: median(this.drawMs),
      finishMs: median(this.finishMs),
      status: this.meeting.status,
      reconnects: this.meeting.reconnects,
      rejected: this.meeting.rejected,
      fps: this.presented.length / (STATS_WINDOW_MS / 1000),
      speakers: perSpeaker,
    };
  }

  showStats() {
    const s = this.stats();
    const speakers = Object.values(s.speakers);
    const glass = median(this.presented.map((p) => p[2]));
    statsBox.textContent = [
      `${s.status}, ${speakers.length} speaker(s)`,
      `${s.fps.toFixed(1)} frames/s shown`,
      `latency ${glass === null ? "-" : glass.toFixed(0)} ms (capture to screen)`,
      `${s.rejected} frames rejected`,
    ].join("\n");
  }

  /** A tile's pixels and the parameters drawn (for the browser tests), from the next animation
   * frame (the drawing buffer is read while it holds the frame). */
  readTile(name) {
    return new Promise((resolve) => this.reads.push({ name, resolve }));
  }

  readNow(name) {
    const tile = this.tiles.get(name);
    if (!tile?.cell || !tile.item) return null;
    const rgb = this.renderer.read(tile.cell);
    let binary = "";
    for (let i = 0; i < rgb.length; i += 8192) binary += String.fromCharCode(...rgb.subarray(i, i + 8192));
    const p = tile.item.parameters;
    return {
      cell: tile.cell,
      rgb: btoa(binary),
      alpha: p.alpha,
      translation: p.translation,
      rotation: p.rotation,
      sequence: tile.item.frame.sequence,
      confidence: tile.item.frame.confidence,
      downscale: tile.delegate.downscale,
    };
  }
}

function keep(list, value, addToLast = false) {
  if (addToLast && list.length) list[list.length - 1] += value;
  else list.push(value);
  if (list.length > 250) list.shift();
}

function median(values) {
  if (!values.length) return null;
  const sorted = [...values].sort((a, b) => a - b);
  return sorted[Math.floor(sorted.length / 2)];
}

async function main() {
  const tenant = query.get("tenant");
  const room = query.get("room");
  const key = fragment.get("key") ?? sessionStorage.getItem("facecodec-key");
  if (!tenant || !room || !key) {
    const form = document.getElementById("login");
    form.style.display = "block";
    stage.style.display = "none";
    form.tenant.value = tenant ?? "";
    form.room.value = room ?? "";
    form.addEventListener("submit", (event) => {
      event.preventDefault();
      sessionStorage.setItem("facecodec-key", form.key.value);
      location.search = `?tenant=${encodeURIComponent(form.tenant.value)}&room=${encodeURIComponent(form.room.value)}`;
    });
    return;
  }
  sessionStorage.setItem("facecodec-key", key);
  if (fragment.has("key")) history.replaceState(null, "", location.pathname + location.search);
  const participant = `page-${crypto.randomUUID().slice(0, 8)}`;
  const meeting = new Meeting({ origin: location.origin, tenant, room, key, participant });
  const page = new Page(meeting);
  window.facecodec = {
    meeting,
    page,
    stats: () => page.stats(),
    readTile: (name) => page.readTile(name),
    shownSequences: (name) => page.shownSequences.get(name) ?? [],
    errors: (name) => meeting.speakers.get(name)?.errors ?? [],
    // Glass-to-glass samples since `from` (an index into them; for the benchmark).
    samples: (from = 0) => ({ next: page.samples.length, samples: page.samples.slice(from) }),
    memory: () => (performance.memory ? performance.memory.usedJSHeapSize : null),
  };
  try {
    await meeting.start();
    statusLine.textContent = `room ${room} of ${tenant}, as ${participant}`;
  } catch (e) {
    statusLine.textContent = `cannot join: ${e.message}`;
    window.facecodec.error = e.message;
  }
  addEventListener("pagehide", () => meeting.stop());
}

main();
