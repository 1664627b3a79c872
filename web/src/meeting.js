// A browser participant of a meeting room (docs/meeting.md, "In a browser"): it joins the room
// at the service as a receiver (the room's end-to-end keys), opens zenoh through its tenant's
// bridge (zenoh-ts, a ticket from the service), follows who is present, fetches each speaker's
// vouched model over HTTPS (its version id checked, cached), opens and verifies every frame
// (SFrame, sender signatures), decodes it with the decoder of proto/SPEC.md and hands the
// renderer one frame per speaker per animation frame.
//
// Every loop over the network is bounded: reconnects back off to 10 s and stop after
// MAX_RECONNECT_S; renewals and queries have timeouts; rings and queues have sizes.

import { Config, Reply, Sample, SampleKind, Session } from "@eclipse-zenoh/zenoh-ts";

import { ArtifactError, loadModel } from "./artifact.js";
import { parseBundle, parseHeader, RoomKeyring, SenderVerifier, SFrameError } from "./sframe.js";
import { decodeFrame, dequantise, StreamGapError, WireFormatError } from "./wire.js";

// Frames received and not yet opened, per speaker (2.5 s at 25 fps): beyond, the oldest are dropped.
const RING = 64;
const KEYFRAME_REQUEST_INTERVAL_MS = 200;
const HEALTH_INTERVAL_MS = 2000;
const HEALTH_TIMEOUT_MS = 1500;
const MAX_RECONNECT_S = 600;
// Decoded frames waiting for an animation frame (one each): a second's worth at 60 Hz, so that
// a burst (frames verified together, a stalled tab) plays out instead of being dropped.
const MAX_QUEUED_FRAMES = 64;
const MODEL_CACHE = "facecodec-models-v1";
const MAX_MODEL_BYTES = 64 * 1024 * 1024;

const withTimeout = (promise, ms, what) =>
  Promise.race([promise, new Promise((_, reject) => setTimeout(() => reject(new Error(`${what}: no answer in ${ms} ms`)), ms))]);

/** The key expressions of one room (proto/keys.py). */
export class RoomKeys {
  constructor(tenant, room) {
    this.prefix = `facecodec/${tenant}/rooms/${room}`;
  }
  params(s) {
    return `${this.prefix}/${s}/params`;
  }
  keyframe(s) {
    return `${this.prefix}/${s}/keyframe`;
  }
  signature(s) {
    return `${this.prefix}/${s}/signature`;
  }
  sign(s) {
    return `${this.prefix}/${s}/sign`;
  }
  hashes(s, kid, last) {
    return `${this.prefix}/${s}/hashes/${kid}/${last}`;
  }
  get allPresence() {
    return `${this.prefix}/*/presence`;
  }
  speakerOf(key) {
    const rest = key.slice(this.prefix.length + 1).split("/");
    return rest[0];
  }
}

/** The service's HTTP API, as the page uses it (same origin, a tenant key). */
export class ServiceClient {
  constructor({ origin, key }) {
    this.origin = origin.replace(/\/$/, "");
    this.key = key;
  }
  async call(method, path, body) {
    const response = await withTimeout(
      fetch(this.origin + path, {
        method,
        headers: { Authorization: `Bearer ${this.key}`, ...(body ? { "Content-Type": "application/json" } : {}) },
        body: body ? JSON.stringify(body) : undefined,
      }),
      10000,
      `${method} ${path}`,
    );
    if (!response.ok) {
      let detail = "";
      try {
        detail = (await response.json()).detail ?? "";
      } catch {
        /* no JSON body */
      }
      throw new Error(`${method} ${path}: ${response.status} ${detail}`);
    }
    return response;
  }
  async join(room, participant) {
    return (await this.call("POST", `/v1/rooms/${room}/participants/${participant}`, {})).json();
  }
  async leave(room, participant) {
    await this.call("DELETE", `/v1/rooms/${room}/participants/${participant}`);
  }
  async ticket() {
    return (await this.call("POST", "/v1/zenoh/tickets")).json();
  }
  /** A speaker's model by version id, from the page's cache or the service (checked). */
  async model(speaker, version) {
    const url = `${this.origin}/v1/speakers/${speaker}/models/${version}`;
    const cache = globalThis.caches ? await caches.open(MODEL_CACHE) : null;
    let bytes = null;
    let cached = false;
    if (cache) {
      const hit = await cache.match(url);
      if (hit) {
        bytes = new Uint8Array(await hit.arrayBuffer());
        cached = true;
      }
    }
    if (!bytes) {
      const response = await this.call("GET", `/v1/speakers/${speaker}/models/${version}`);
      const length = Number(response.headers.get("content-length") ?? 0);
      if (length > MAX_MODEL_BYTES) throw new ArtifactError(`model of ${speaker}: ${length} bytes, more than allowed`);
      bytes = new Uint8Array(await response.arrayBuffer());
    }
    const model = await loadModel(bytes, { maxBytes: MAX_MODEL_BYTES });
    if (model.versionId !== version) {
      if (cached) await cache.delete(url);
      throw new ArtifactError(`model of ${speaker}: version ${model.versionId}, the room vouches for ${version}`);
    }
    if (cache && !cached) await cache.put(url, new Response(bytes, { headers: { "Content-Type": "application/zip" } }));
    return { model, cached };
  }
}

/** One speaker as this page sees it. */
class Speaker {
  constructor(name) {
    this.name = name;
    this.model = null;
    this.modelId = null;
    this.version = null;
    this.state = null; // the wire decoder's
    this.queue = []; // decoded frames waiting for an animation frame
    this.shown = null; // the last frame drawn
    this.chain = Promise.resolve(); // frames are opened and decoded in arrival order
    this.subscribers = [];
    this.verifier = null;
    this.lastKeyframeRequest = 0;
    this.stats = { received: 0, decoded: 0, rejected: 0, shown: 0, dropped: 0, latencyMs: [] };
    this.joining = false;
    this.renderer = null; // what the page builds for it (delegate + GPU objects)
  }
}

/**
 * A meeting room followed by this page. `onSpeakers(speakers)` is called when the set changes;
 * `takeFrames()` hands the page the next frame of each speaker to draw.
 */
export class Meeting {
  constructor({ origin, bridgeOrigin, tenant, room, key, participant, log = console }) {
    this.service = new ServiceClient({ origin, key });
    this.bridgeOrigin = bridgeOrigin ?? origin.replace(/^http/, "ws");
    this.tenant = tenant;
    this.room = room;
    this.participant = participant;
    this.keys = new RoomKeys(tenant, room);
    this.keyring = new RoomKeyring();
    this.speakers = new Map();
    this.present = new Set();
    this.session = null;
    this.log = log;
    this.leaseS = 10;
    this.stopped = false;
    this.status = "starting";
    this.reconnects = 0;
    this.onSpeakers = () => {};
    this.onModel = async () => {};
    this.rejected = 0;
  }

  async start() {
    await this.renew();
    await this.connect();
    this.renewTimer = setInterval(() => this.renew().catch((e) => this.log.warn(`renewing the room keys: ${e.message}`)), (this.leaseS * 1000) / 3);
    this.healthTimer = setInterval(() => this.checkHealth(), HEALTH_INTERVAL_MS);
    this.expireTimer = setInterval(() => this.expireSignatures(), 250);
  }

  async stop() {
    this.stopped = true;
    clearInterval(this.renewTimer);
    clearInterval(this.healthTimer);
    clearInterval(this.expireTimer);
    await this.closeSession();
    try {
      await this.service.leave(this.room, this.participant);
    } catch {
      /* the lease lapses anyway */
    }
  }

  /** Join (or renew): the room's current keys. */
  async renew() {
    const answer = await this.service.join(this.room, this.participant);
    this.leaseS = answer.lease_s;
    const bundle = parseBundle(answer);
    if (await this.keyring.update(bundle)) {
      for (const speaker of this.speakers.values()) this.updateVerifier(speaker);
      for (const name of this.present) if (!this.speakers.get(name)?.model) this.join(name);
    }
  }

  async connect() {
    const ticket = await this.service.ticket();
    const locator = `${this.bridgeOrigin}${ticket.path}?ticket=${encodeURIComponent(ticket.ticket)}`;
    this.session = await withTimeout(Session.open(new Config(locator, 2000)), 30000, "opening zenoh");
    this.status = "connected";
    this.presence = await this.session.liveliness().declareSubscriber(this.keys.allPresence, {
      history: true,
      handler: (sample) => this.onPresence(sample),
    });
    for (const speaker of this.speakers.values()) {
      if (speaker.model) await this.subscribe(speaker);
    }
  }

  async closeSession() {
    const session = this.session;
    this.session = null;
    for (const speaker of this.speakers.values()) speaker.subscribers = [];
    if (session) {
      try {
        await withTimeout(session.close(), 2000, "closing zenoh");
      } catch {
        /* a dropped link closes itself */
      }
    }
  }

  /** A dropped link is seen here (zenoh-ts does not say): reconnect with a new ticket. */
  async checkHealth() {
    if (this.stopped || this.checking) return;
    this.checking = true;
    try {
      if (this.session) await withTimeout(this.session.info(), HEALTH_TIMEOUT_MS, "zenoh session");
    } catch (e) {
      this.log.warn(`zenoh link lost (${e.message}): reconnecting`);
      await this.reconnect();
    } finally {
      this.checking = false;
    }
  }

  async reconnect() {
    this.status = "reconnecting";
    await this.closeSession();
    const started = Date.now();
    let wait = 250;
    while (!this.stopped && Date.now() - started < MAX_RECONNECT_S * 1000) {
      try {
        await this.connect();
        this.reconnects += 1;
        for (const speaker of this.speakers.values()) {
          speaker.state = null; // the stream starts again at a key frame
          this.requestKeyframe(speaker, true);
        }
        return;
      } catch (e) {
        this.log.warn(`reconnecting: ${e.message}`);
        await new Promise((r) => setTimeout(r, wait));
        wait = Math.min(wait * 2, 10000);
      }
    }
    this.status = "disconnected";
  }

  onPresence(sample) {
    const name = this.keys.speakerOf(sample.keyexpr().toString());
    if (sample.kind() === SampleKind.PUT) {
      this.present.add(name);
      this.join(name);
    } else {
      this.present.delete(name);
      const speaker = this.speakers.get(name);
      if (speaker) {
        this.speakers.delete(name);
        for (const s of speaker.subscribers) s.undeclare().catch(() => {});
        this.onSpeakers(this.speakers);
      }
    }
  }

  async join(name) {
    let speaker = this.speakers.get(name);
    if (speaker?.model || speaker?.joining) return;
    const version = this.keyring.vouchedVersion(name);
    if (!version) {
      // Not a sender of the keys held: they were renewed before it joined.
      this.renew().catch(() => {});
      return;
    }
    if (!speaker) {
      speaker = new Speaker(name);
      this.speakers.set(name, speaker);
    }
    speaker.joining = true;
    try {
      const started = performance.now();
      const { model, cached } = await this.service.model(name, version);
      speaker.model = model;
      speaker.version = version;
      speaker.modelId = version.slice(0, 16);
      speaker.fetchMs = performance.now() - started;
      speaker.modelCached = cached;
      this.updateVerifier(speaker);
      await this.onModel(speaker);
      await this.subscribe(speaker);
      this.onSpeakers(this.speakers);
    } catch (e) {
      this.log.warn(`joining ${name}: ${e.message}`);
      setTimeout(() => this.present.has(name) && this.join(name), 2000);
    } finally {
      speaker.joining = false;
    }
  }

  updateVerifier(speaker) {
    const kids = this.keyring.signedKids(speaker.name);
    if (!kids.size) {
      speaker.verifier = null;
      return;
    }
    speaker.verifier ??= new SenderVerifier(this.keys.params(speaker.name));
    speaker.verifier.setKids(new Map([...kids].map(([kid, s]) => [kid, [s.signingKey, s.issuedAt]])));
  }

  async subscribe(speaker) {
    if (!this.session) return;
    const name = speaker.name;
    const params = await this.session.declareSubscriber(this.keys.params(name), {
      handler: (sample) => this.onFrame(speaker, sample.payload().toBytes()),
    });
    // Signatures are judged in arrival order with the frames (one chain): a signature never
    // overtakes the frames it covers while they are still being opened.
    const signature = await this.session.declareSubscriber(this.keys.signature(name), {
      handler: (sample) => {
        const data = sample.payload().toBytes();
        speaker.chain = speaker.chain.then(() => this.onSignature(speaker, data)).catch(() => {});
      },
    });
    speaker.subscribers = [params, signature];
    this.requestKeyframe(speaker, true);
  }

  requestKeyframe(speaker, force = false) {
    const now = performance.now();
    if (!this.session || (!force && now - speaker.lastKeyframeRequest < KEYFRAME_REQUEST_INTERVAL_MS)) return;
    speaker.lastKeyframeRequest = now;
    this.session.get(this.keys.keyframe(speaker.name), { handler: () => {} }).catch(() => {});
  }

  onFrame(speaker, sealed) {
    const receivedMs = Date.now();
    speaker.stats.received += 1;
    if (speaker.pending >= RING) {
      speaker.stats.dropped += 1;
      return;
    }
    speaker.pending = (speaker.pending ?? 0) + 1;
    speaker.chain = speaker.chain
      .then(() => this.open(speaker, sealed, receivedMs))
      .catch((e) => this.log.error(`${speaker.name}: ${e.message}`))
      .finally(() => (speaker.pending -= 1));
  }

  async open(speaker, sealed, receivedMs) {
    const started = performance.now();
    const keyExpr = this.keys.params(speaker.name);
    let plaintext;
    let judged = null;
    try {
      if (this.keyring.isNewerKid(sealed)) await this.renew();
      plaintext = await this.keyring.open(sealed, speaker.name, keyExpr);
      const [kid] = parseHeader(sealed);
      if (speaker.verifier?.holds(kid)) {
        judged = await speaker.verifier.admit(sealed, performance.now() / 1000, Date.now() / 1000);
        if (judged.ctr > 0 && judged.ctr % 24 === 0 && speaker.verifier.strict(performance.now() / 1000)) {
          this.session?.get(this.keys.sign(speaker.name), { handler: () => {} }).catch(() => {});
        }
      }
    } catch (e) {
      if (!(e instanceof SFrameError)) throw e;
      this.reject(speaker, e);
      return;
    }
    try {
      const predictor = speaker.model.contract.fap_predictor ?? null;
      const out = decodeFrame(plaintext, speaker.state, { predictor });
      if (out.frame.key && out.frame.modelId !== speaker.modelId) {
        throw new WireFormatError(`key frame of model ${out.frame.modelId}, the room vouches for ${speaker.modelId}`);
      }
      if (out.frame.nAlpha !== speaker.model.nParams) {
        throw new WireFormatError(`value out of range: ${out.frame.nAlpha} parameters, the model has ${speaker.model.nParams}`);
      }
      speaker.state = out.state;
      speaker.stats.decoded += 1;
      speaker.decodeMs = [...(speaker.decodeMs ?? []).slice(-249), performance.now() - started];
      const item = { frame: out.frame, parameters: dequantise(out.frame.values, speaker.model.contract.steps), receivedMs, judged };
      if (judged) judged.item = item;
      if (speaker.verifier?.strict(performance.now() / 1000) && judged) return; // shown once verified
      item.queued = true;
      speaker.queue.push(item);
      if (speaker.queue.length > MAX_QUEUED_FRAMES) {
        speaker.stats.dropped += speaker.queue.length - 1;
        speaker.queue = speaker.queue.slice(-1);
      }
    } catch (e) {
      if (!(e instanceof WireFormatError)) throw e;
      if (e instanceof StreamGapError) {
        // Joined mid-stream or lost frames: wait for the key frame asked for (not a rejection).
        speaker.state = null;
        speaker.stats.awaitingKey = (speaker.stats.awaitingKey ?? 0) + 1;
      } else {
        this.reject(speaker, e);
      }
      this.requestKeyframe(speaker);
    }
  }

  reject(speaker, error) {
    speaker.stats.rejected += 1;
    this.rejected += 1;
    this.noteError(speaker, `${error.name}: ${error.message}`);
  }

  noteError(speaker, text) {
    speaker.lastError = text;
    speaker.errors = [...(speaker.errors ?? []).slice(-31), text];
  }

  async onSignature(speaker, data) {
    const verifier = speaker.verifier;
    if (!verifier) return;
    const verdict = await verifier.takeSignature(data, performance.now() / 1000, Date.now() / 1000);
    this.settle(speaker, verdict);
    if (verdict.askHashes && this.session) {
      const [kid, last] = verdict.askHashes;
      this.session
        .get(this.keys.hashes(speaker.name, kid, last), {
          handler: async (reply) => {
            const result = reply instanceof Reply ? reply.result() : null;
            if (result instanceof Sample) this.settle(speaker, await verifier.takeHashes(result.payload().toBytes(), performance.now() / 1000));
          },
        })
        .catch(() => {});
    }
  }

  settle(speaker, verdict) {
    for (const j of verdict.forged ?? []) this.withdraw(speaker, j, "forged");
    if (speaker.verifier?.strict(performance.now() / 1000)) {
      for (const j of verdict.verified ?? []) {
        if (j.item && !j.item.queued) {
          j.item.queued = true;
          speaker.queue.push(j.item);
        }
      }
    }
  }

  expireSignatures() {
    for (const speaker of this.speakers.values()) {
      if (!speaker.verifier) continue;
      for (const j of speaker.verifier.expire(performance.now() / 1000)) this.withdraw(speaker, j, "unsigned");
    }
  }

  withdraw(speaker, judged, why) {
    speaker.stats.rejected += 1;
    this.rejected += 1;
    this.noteError(speaker, `SFrameError: sealed frame: counter ${judged.ctr} of KID ${judged.kid} ${why}`);
    speaker.queue = speaker.queue.filter((item) => item !== judged.item);
    if (speaker.shown === judged.item) speaker.withdrawn = true;
  }

  /** The next frame of each speaker to draw now (a name -> item map; one per speaker at most). */
  takeFrames() {
    const out = new Map();
    for (const speaker of this.speakers.values()) {
      if (!speaker.model || !speaker.renderer) continue;
      const item = speaker.queue.shift();
      if (item) out.set(speaker.name, item);
    }
    return out;
  }
}
