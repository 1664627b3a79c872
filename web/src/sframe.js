// The end-to-end envelope (proto/SPEC.md section 7): SFrame (RFC 9605, suites 0x0001-0x0003)
// with WebCrypto, the room key bundle, a receiver's keyring and the sender signatures.
// No hand-written cryptography: AES-CTR, HMAC-SHA256, HKDF, SHA-256 and Ed25519 are WebCrypto's.

const subtle = globalThis.crypto.subtle;
const encoder = new TextEncoder();

export class SFrameError extends Error {
  get name() {
    return "SFrameError";
  }
}

export const SUITES = new Map([
  [1, { id: 1, tagBytes: 10 }],
  [2, { id: 2, tagBytes: 8 }],
  [3, { id: 3, tagBytes: 4 }],
]);
export const REPLAY_WINDOW = 64n;
export const SENDERS_PER_EPOCH = 256;
const MAX_U64 = (1n << 64n) - 1n;

export const epochOf = (kid) => Math.floor(kid / SENDERS_PER_EPOCH);

export function fromHex(hex) {
  const out = new Uint8Array(hex.length / 2);
  for (let i = 0; i < out.length; i++) out[i] = parseInt(hex.slice(2 * i, 2 * i + 2), 16);
  return out;
}

export function toHex(bytes) {
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}

const concat = (...parts) => {
  const out = new Uint8Array(parts.reduce((n, p) => n + p.length, 0));
  let at = 0;
  for (const p of parts) {
    out.set(p, at);
    at += p.length;
  }
  return out;
};

function bigEndian(value, n) {
  const out = new Uint8Array(n);
  let v = BigInt(value);
  for (let i = n - 1; i >= 0; i--) {
    out[i] = Number(v & 0xffn);
    v >>= 8n;
  }
  return out;
}

/** [kid, ctr, headerLength] of a sealed frame (RFC 9605 4.3); KID and CTR as Numbers. */
export function parseHeader(data) {
  if (!data.length) throw new SFrameError("sealed frame: empty");
  const config = data[0];
  let pos = 1;
  const read = (n, what) => {
    if (data.length < pos + n) throw new SFrameError(`sealed frame: ${data.length} bytes, too short for a ${n}-byte ${what}`);
    let v = 0n;
    for (let i = 0; i < n; i++) v = (v << 8n) | BigInt(data[pos + i]);
    pos += n;
    return v;
  };
  const kid = config & 0x80 ? read(((config >> 4) & 7) + 1, "KID") : BigInt((config >> 4) & 7);
  const ctr = config & 0x08 ? read((config & 7) + 1, "CTR") : BigInt(config & 7);
  // KIDs the service issues are small Numbers; a larger one (never a key held) stays exact.
  return [kid <= BigInt(Number.MAX_SAFE_INTEGER) ? Number(kid) : kid, ctr, pos];
}

async function hkdf(baseKey, info, bytes) {
  const key = await subtle.importKey("raw", baseKey, "HKDF", false, ["deriveBits"]);
  const bits = await subtle.deriveBits({ name: "HKDF", hash: "SHA-256", salt: new Uint8Array(0), info }, key, 8 * bytes);
  return new Uint8Array(bits);
}

/** The SFrame key schedule (RFC 9605 4.4.2): {kid, suite, encKey, authKey, salt, raw}. */
export async function deriveKey(baseKey, kid, suite = SUITES.get(3)) {
  const suffix = concat(bigEndian(kid, 8), bigEndian(suite.id, 2));
  const secret = await hkdf(baseKey, concat(encoder.encode("SFrame 1.0 Secret key "), suffix), 48);
  const salt = await hkdf(baseKey, concat(encoder.encode("SFrame 1.0 Secret salt "), suffix), 12);
  const encRaw = secret.slice(0, 16);
  const authRaw = secret.slice(16);
  return {
    kid,
    suite,
    salt,
    raw: { encKey: encRaw, authKey: authRaw },
    encKey: await subtle.importKey("raw", encRaw, "AES-CTR", false, ["decrypt"]),
    authKey: await subtle.importKey("raw", authRaw, { name: "HMAC", hash: "SHA-256" }, false, ["sign"]),
  };
}

function nonceOf(key, ctr) {
  const counter = bigEndian(ctr, 12);
  return key.salt.map((b, i) => b ^ counter[i]);
}

async function tagOf(key, nonce, aad, ct) {
  const t = key.suite.tagBytes;
  const data = concat(bigEndian(aad.length, 8), bigEndian(ct.length, 8), bigEndian(t, 8), nonce, aad, ct);
  return new Uint8Array(await subtle.sign("HMAC", key.authKey, data)).slice(0, t);
}

function equalBytes(a, b) {
  if (a.length !== b.length) return false;
  let diff = 0;
  for (let i = 0; i < a.length; i++) diff |= a[i] ^ b[i];
  return diff === 0;
}

/** [ctr, plaintext] of a frame sealed with `key` over `metadata`; SFrameError if it is not. */
export async function openFrame(key, data, metadata) {
  const [kid, ctr, n] = parseHeader(data);
  if (kid !== key.kid) throw new SFrameError(`sealed frame: KID ${kid}, expected ${key.kid}`);
  const t = key.suite.tagBytes;
  if (data.length < n + t) throw new SFrameError(`sealed frame: ${data.length} bytes, shorter than its header and tag`);
  const header = data.slice(0, n);
  const ct = data.slice(n, data.length - t);
  const nonce = nonceOf(key, ctr);
  const expected = await tagOf(key, nonce, concat(header, metadata), ct);
  if (!equalBytes(expected, data.slice(data.length - t))) {
    throw new SFrameError("sealed frame: authentication tag does not match (forged, altered or another key)");
  }
  const plain = await subtle.decrypt({ name: "AES-CTR", counter: concat(nonce, new Uint8Array(4)), length: 32 }, key.encKey, ct);
  return [ctr, new Uint8Array(plain)];
}

const NAME = /^[a-z0-9][a-z0-9_-]{0,63}$/;

function checkName(value, what) {
  if (typeof value !== "string" || !NAME.test(value)) throw new Error(`room key bundle: ${what} is not a valid name`);
  return value;
}

/** Parse untrusted bundle JSON (SPEC 7.2); Error naming the first thing wrong. */
export function parseBundle(doc) {
  if (typeof doc !== "object" || doc === null || Array.isArray(doc)) throw new Error("room key bundle: expected a JSON object");
  const isInt = (v) => Number.isInteger(v);
  const sender = (item, where) => {
    if (typeof item !== "object" || item === null) throw new Error(`room key bundle: ${where} is not an object`);
    const { kid, key, model_version: version, signing_key: signing } = item;
    const issued = item.issued_at ?? 0;
    if (!isInt(kid) || kid < 0 || BigInt(kid) > MAX_U64) throw new Error(`room key bundle: ${where}.kid must be a 64-bit unsigned integer`);
    if (typeof key !== "string" || key.length < 32 || key.length > 128 || !/^([0-9a-f]{2})+$/i.test(key)) {
      throw new Error(`room key bundle: ${where}.key must be 32-128 hex digits`);
    }
    if (version !== null && version !== undefined && !(typeof version === "string" && /^[0-9a-f]{64}$/.test(version))) {
      throw new Error(`room key bundle: ${where}.model_version must be a 64-hex-digit version id`);
    }
    if (signing !== null && signing !== undefined && !(typeof signing === "string" && /^[0-9a-f]{64}$/i.test(signing))) {
      throw new Error(`room key bundle: ${where}.signing_key must be 64 hex digits`);
    }
    if (typeof issued !== "number" || !(issued >= 0 && issued < 1e11)) throw new Error(`room key bundle: ${where}.issued_at must be unix seconds`);
    return {
      speaker: checkName(item.speaker, `${where}.speaker`),
      kid,
      baseKey: fromHex(key),
      modelVersion: version ?? null,
      signingKey: signing ? fromHex(signing) : null,
      issuedAt: issued,
    };
  };
  const suite = SUITES.get(doc.suite);
  if (!suite) throw new Error(`room key bundle: unknown cipher suite ${JSON.stringify(doc.suite)}`);
  if (!isInt(doc.epoch) || doc.epoch < 0) throw new Error("room key bundle: epoch must be a non-negative integer");
  if (!Array.isArray(doc.senders) || doc.senders.length > 256) throw new Error("room key bundle: senders must be a list of at most 256");
  const senders = doc.senders.map((s, i) => sender(s, `senders[${i}]`));
  if (new Set(senders.map((s) => s.kid)).size !== senders.length || new Set(senders.map((s) => s.speaker)).size !== senders.length) {
    throw new Error("room key bundle: two senders share a KID or a speaker");
  }
  const session = doc.session ?? "";
  if (typeof session !== "string" || session.length > 64) throw new Error("room key bundle: session must be a string of at most 64 characters");
  return {
    tenant: checkName(doc.tenant, "tenant"),
    room: checkName(doc.room, "room"),
    epoch: doc.epoch,
    suite,
    senders,
    own: doc.own ? sender(doc.own, "own") : null,
    session,
  };
}

const sameSenders = (a, b) =>
  a.length === b.length &&
  a.every((s, i) => s.kid === b[i].kid && s.speaker === b[i].speaker && toHex(s.baseKey) === toHex(b[i].baseKey) &&
    s.modelVersion === b[i].modelVersion && (s.signingKey ? toHex(s.signingKey) : null) === (b[i].signingKey ? toHex(b[i].signingKey) : null));

/**
 * A receiver's keys of one room (SPEC 7.2, 7.3): the current bundle's and the previous one's,
 * each KID bound to its speaker, with a replay window per KID of a sender that does not sign.
 */
export class RoomKeyring {
  constructor() {
    this.bundle = null;
    this.previous = null;
    this.keys = new Map(); // kid -> {key, speaker, sender}
    this.windows = new Map(); // kid -> {highest: BigInt, seen: BigInt}
  }

  get epoch() {
    return this.bundle ? this.bundle.epoch : -1;
  }

  /** Take a bundle; false (ignored) when it is not newer than the one held. */
  async update(bundle) {
    if (this.bundle && bundle.session !== this.bundle.session) {
      this.previous = this.bundle;
      for (const s of bundle.senders) this.windows.delete(s.kid);
    } else if (this.bundle) {
      if (bundle.epoch < this.bundle.epoch) return false;
      if (bundle.epoch === this.bundle.epoch && sameSenders(bundle.senders, this.bundle.senders)) return false;
      if (bundle.epoch > this.bundle.epoch) this.previous = this.bundle;
    }
    this.bundle = bundle;
    const keys = new Map();
    for (const b of [this.previous, this.bundle]) {
      if (!b) continue;
      for (const s of b.senders) keys.set(s.kid, { key: await deriveKey(s.baseKey, s.kid, b.suite), speaker: s.speaker, sender: s });
    }
    this.keys = keys;
    for (const kid of [...this.windows.keys()]) if (!keys.has(kid)) this.windows.delete(kid);
    return true;
  }

  /** The model version the service vouches for `speaker` (null: not a sender here). */
  vouchedVersion(speaker) {
    const s = this.bundle?.senders.find((x) => x.speaker === speaker);
    return s ? s.modelVersion : null;
  }

  /** The KIDs held of `speaker` whose sender signs: kid -> sender. */
  signedKids(speaker) {
    return new Map([...this.keys].filter(([, v]) => v.speaker === speaker && v.sender.signingKey).map(([k, v]) => [k, v.sender]));
  }

  /** Whether `data` is sealed under one of the next 16 epochs (time to fetch the bundle). */
  isNewerKid(data) {
    let kid;
    try {
      [kid] = parseHeader(data);
    } catch {
      return false;
    }
    if (typeof kid === "bigint") return false;
    return !this.keys.has(kid) && this.epoch < epochOf(kid) && epochOf(kid) <= this.epoch + 16;
  }

  /** The plaintext of a frame `speaker` published on `keyExpr`; SFrameError naming why not. */
  async open(data, speaker, keyExpr) {
    const [kid] = parseHeader(data);
    const held = this.keys.get(kid);
    if (!held) throw new SFrameError(`sealed frame: KID ${kid} is not a key of this room (epoch ${this.epoch})`);
    if (held.speaker !== speaker) throw new SFrameError(`sealed frame: KID ${kid} is ${held.speaker}'s key, not ${speaker}'s`);
    const [ctr, plaintext] = await openFrame(held.key, data, encoder.encode(keyExpr));
    if (held.sender.signingKey) return plaintext; // its signatures move its floor (SenderVerifier)
    const window = this.windows.get(kid) ?? { highest: -1n, seen: 0n };
    if (ctr > window.highest) {
      const shift = ctr - window.highest;
      window.seen = shift < REPLAY_WINDOW ? ((window.seen << shift) | 1n) & ((1n << REPLAY_WINDOW) - 1n) : 1n;
      window.highest = ctr;
    } else {
      const back = window.highest - ctr;
      if (back >= REPLAY_WINDOW || (window.seen >> back) & 1n) {
        throw new SFrameError(`sealed frame: counter ${ctr} of KID ${kid} replayed or too old`);
      }
      window.seen |= 1n << back;
    }
    this.windows.set(kid, window);
    return plaintext;
  }
}

// Sender signatures (SPEC 7.4).

export const SIGNATURE_DEADLINE_S = 1.5;
export const STRICT_FOR_S = 10;
const MAX_COUNTERS_PER_S = 256;
const CLOCK_SLACK_S = 30;
const MAX_PENDING = 512;
const MAX_CANDIDATES = 4;
const KEPT_PERIODS = 8;
const DOMAIN = encoder.encode("facecodec frame signature v1\u0000");

export async function sha256(bytes) {
  return new Uint8Array(await subtle.digest("SHA-256", bytes));
}

export const chainDigest = (hashes) => sha256(concat(...hashes));

export function signedMessage({ keyExpr, kid, first, last, count, digest }) {
  return concat(DOMAIN, encoder.encode(keyExpr), new Uint8Array([0]), bigEndian(kid, 8), bigEndian(first, 8), bigEndian(last, 8), bigEndian(count, 4), digest);
}

function readVarint(data, pos, what, label) {
  let value = 0n;
  let shift = 0n;
  for (;;) {
    if (pos >= data.length) throw new Error(`${label}: cut short in its ${what}`);
    const byte = data[pos++];
    value |= BigInt(byte & 0x7f) << shift;
    if (!(byte & 0x80)) return [Number(value), pos];
    shift += 7n;
    if (shift > 63n) throw new Error(`${label}: ${what} longer than 64 bits`);
  }
}

/** Parse a signature message: {kid, last, span, count, first, signature}. */
export function parseSignature(data) {
  const label = "frame signature";
  if (data.length > 128) throw new Error(`${label}: ${data.length} bytes, at most 128`);
  let pos = 0;
  let kid, last, span, count;
  [kid, pos] = readVarint(data, pos, "KID", label);
  [last, pos] = readVarint(data, pos, "last counter", label);
  [span, pos] = readVarint(data, pos, "span", label);
  [count, pos] = readVarint(data, pos, "count", label);
  if (span > last || count > span + 1 || count === 0) throw new Error(`${label}: ${count} frames in counters ${last - span}..${last}`);
  if (data.length - pos !== 64) throw new Error(`${label}: ${data.length - pos} signature bytes, expected 64`);
  return { kid, last, span, count, first: last - span, signature: data.slice(pos) };
}

/** Parse a hash list: [kid, last, hashes]. */
export function parseHashList(data) {
  const magic = encoder.encode("FCH1");
  if (data.length > 65536 || !magic.every((b, i) => data[i] === b)) throw new Error("frame hash list: not one (magic or size)");
  let pos = 4;
  let kid, last;
  [kid, pos] = readVarint(data, pos, "KID", "frame hash list");
  [last, pos] = readVarint(data, pos, "last counter", "frame hash list");
  const body = data.slice(pos);
  if (!body.length || body.length % 32) throw new Error(`frame hash list: ${body.length} bytes of hashes, not a multiple of 32`);
  const hashes = [];
  for (let i = 0; i < body.length; i += 32) hashes.push(body.slice(i, i + 32));
  return [kid, last, hashes];
}

/**
 * A receiver's judgement of one signing sender's frames (SPEC 7.4). Frames are admitted once
 * their tag verified (pending), then verified or found forged by signatures and hash lists, or
 * unsigned when none comes within SIGNATURE_DEADLINE_S.
 */
export class SenderVerifier {
  constructor(keyExpr) {
    this.keyExpr = keyExpr;
    this.kids = new Map();
    this.strictUntil = -Infinity;
    this.badSignatures = 0;
    this.refused = 0;
  }

  /** kid -> [publicKey (32 bytes), issuedAt]; a KID kept keeps its state. */
  async setKids(kids) {
    const states = new Map();
    for (const [kid, [publicKey, issuedAt]] of kids) {
      let state = this.kids.get(kid);
      if (!state || toHex(state.publicRaw) !== toHex(publicKey) || state.issuedAt !== issuedAt) {
        state = {
          publicRaw: publicKey,
          publicKey: await subtle.importKey("raw", publicKey, { name: "Ed25519" }, false, ["verify"]),
          issuedAt,
          floor: -1,
          signedAt: null,
          pending: new Map(),
          size: 0,
          contested: new Map(),
        };
      }
      states.set(kid, state);
    }
    this.kids = states;
  }

  holds(kid) {
    return this.kids.has(kid);
  }

  strict(now) {
    return now < this.strictUntil;
  }

  bound(state, now, wall) {
    let bound = (Math.max(0, wall - state.issuedAt) + CLOCK_SLACK_S) * MAX_COUNTERS_PER_S;
    if (state.signedAt !== null) bound = Math.min(bound, state.floor + (now - state.signedAt + 2) * MAX_COUNTERS_PER_S);
    return bound;
  }

  /** Take a frame whose tag verified: a judged record; SFrameError when it is refused. */
  async admit(sealed, now, wall) {
    const [kid, ctrBig] = parseHeader(sealed);
    const ctr = Number(ctrBig);
    const state = this.kids.get(kid);
    if (!state) throw new SFrameError(`sealed frame: KID ${kid} is not this sender's`);
    if (ctr <= state.floor) {
      this.refused += 1;
      throw new SFrameError(`sealed frame: counter ${ctr} of KID ${kid} replayed or too old (signed up to ${state.floor})`);
    }
    if (ctr > this.bound(state, now, wall)) {
      this.refused += 1;
      throw new SFrameError(`sealed frame: counter ${ctr} of KID ${kid} is beyond what its sender can have sent`);
    }
    const digest = toHex(await sha256(sealed));
    const same = state.pending.get(ctr) ?? [];
    if (same.some((j) => j.digest === digest)) {
      this.refused += 1;
      throw new SFrameError(`sealed frame: counter ${ctr} of KID ${kid} replayed`);
    }
    if (same.length >= MAX_CANDIDATES || state.size >= MAX_PENDING) {
      this.refused += 1;
      throw new SFrameError(`sealed frame: too many frames of KID ${kid} await their signature`);
    }
    if (same.length) this.strictUntil = now + STRICT_FOR_S;
    const judged = { kid, ctr, digest, arrived: now, state: "pending", item: null };
    same.push(judged);
    state.pending.set(ctr, same);
    state.size += 1;
    return judged;
  }

  /** Judge the frames a signature covers: {verified, forged, askHashes}. */
  async takeSignature(data, now, wall) {
    let sig;
    try {
      sig = parseSignature(data);
    } catch {
      this.badSignatures += 1;
      return { verified: [], forged: [], askHashes: null };
    }
    const state = this.kids.get(sig.kid);
    if (!state || sig.last <= state.floor || sig.last > this.bound(state, now, wall)) return { verified: [], forged: [], askHashes: null };
    const candidates = [];
    for (let ctr = Math.max(sig.first, state.floor + 1); ctr <= sig.last; ctr++) candidates.push(...(state.pending.get(ctr) ?? []));
    const clean = candidates.length === sig.count && new Set(candidates.map((j) => j.ctr)).size === candidates.length;
    if (clean) {
      const digest = await chainDigest(candidates.map((j) => fromHex(j.digest)));
      if (await this.valid(state, sig, digest)) {
        this.moveFloor(state, sig.last, now);
        return { ...this.settle(state, new Set(candidates.map((j) => j.digest)), sig.first, sig.last, now), askHashes: null };
      }
    }
    if (state.contested.size >= KEPT_PERIODS) {
      const oldest = [...state.contested].sort((a, b) => a[1].since - b[1].since)[0][0];
      state.contested.delete(oldest);
    }
    state.contested.set(sig.last, { first: sig.first, count: sig.count, signature: sig.signature, since: now });
    return { verified: [], forged: [], askHashes: [sig.kid, sig.last] };
  }

  /** Judge a contested period by its sender's hash list. */
  async takeHashes(data, now) {
    let kid, last, hashes;
    try {
      [kid, last, hashes] = parseHashList(data);
    } catch {
      return { verified: [], forged: [] };
    }
    const state = this.kids.get(kid);
    const period = state?.contested.get(last);
    if (!period || hashes.length !== period.count) return { verified: [], forged: [] };
    const sig = { kid, last, first: period.first, count: period.count, signature: period.signature };
    if (!(await this.valid(state, sig, await chainDigest(hashes)))) return { verified: [], forged: [] };
    state.contested.delete(last);
    this.moveFloor(state, last, now);
    return this.settle(state, new Set(hashes.map(toHex)), period.first, last, now);
  }

  /** Frames not verified within the deadline: unsigned (and the sender shown strictly). */
  expire(now) {
    const unsigned = [];
    for (const state of this.kids.values()) {
      for (const [last, period] of [...state.contested]) if (now - period.since > SIGNATURE_DEADLINE_S) state.contested.delete(last);
      for (const [ctr, judged] of [...state.pending]) {
        const kept = judged.filter((j) => {
          if (now - j.arrived > SIGNATURE_DEADLINE_S) {
            j.state = "unsigned";
            unsigned.push(j);
            state.size -= 1;
            return false;
          }
          return true;
        });
        if (kept.length) state.pending.set(ctr, kept);
        else state.pending.delete(ctr);
      }
    }
    if (unsigned.length) this.strictUntil = now + STRICT_FOR_S;
    return unsigned;
  }

  async valid(state, sig, digest) {
    const message = signedMessage({ keyExpr: this.keyExpr, kid: sig.kid, first: sig.first, last: sig.last, count: sig.count, digest });
    const ok = await subtle.verify({ name: "Ed25519" }, state.publicKey, sig.signature, message);
    if (!ok) this.badSignatures += 1;
    return ok;
  }

  moveFloor(state, last, now) {
    state.floor = Math.max(state.floor, last);
    state.signedAt = now;
  }

  settle(state, genuine, first, last, now) {
    const verified = [];
    const forged = [];
    for (const ctr of [...state.pending.keys()].filter((c) => c >= first && c <= last)) {
      for (const j of state.pending.get(ctr)) {
        state.size -= 1;
        if (genuine.has(j.digest)) {
          genuine.delete(j.digest);
          j.state = "verified";
          verified.push(j);
        } else {
          j.state = "forged";
          forged.push(j);
        }
      }
      state.pending.delete(ctr);
    }
    if (forged.length) this.strictUntil = now + STRICT_FOR_S;
    verified.sort((a, b) => a.ctr - b.ctr);
    return { verified, forged };
  }
}
