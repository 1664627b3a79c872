// facecodec parameter frames, versions 1 and 2: a decoder written from proto/SPEC.md
// (sections 1-6). Pure: no I/O, no DOM; runs in the page and in node.
//
// A decoded frame is {key, sequence, timestampUs (BigInt), periodUs100, confidence, modelId
// (16 hex digits), values, nAlpha, fapNumbers, faps, version, secondOrder}. decodeFrame(data,
// state, {predictor}) returns {frame, state}; the state is immutable (a new one per frame), so a
// refused frame leaves the caller's state as it was (SPEC section 3, last paragraph).

import { FAP_BY_NUMBER } from "./fap_table.js";

export const MAX_FRAME_BYTES = 4096;
export const MAX_ABS_VALUE = 2 ** 23 - 1;
export const MAX_TIMESTAMP_US = (1n << 56n) - 1n;
const MAX_EG_ZEROS = 32;
const RICE_ESCAPE = 12;
const RICE_MAX_K = 20;
const RICE_RESET = 32;

/** A frame that is not a frame: the message is exactly one of SPEC section 3's. */
export class WireFormatError extends Error {
  get name() {
    return "WireFormatError";
  }
}

/** A frame that cannot follow the state held: the receiver asks for a key frame. */
export class StreamGapError extends WireFormatError {
  constructor(message, framesLost = 0) {
    super(message);
    this.framesLost = framesLost;
  }
  get name() {
    return "StreamGapError";
  }
}

class Truncated extends Error {}

/** Bits MSB first; reading past the end throws Truncated. */
class BitReader {
  constructor(bytes, startBit = 0) {
    this.bytes = bytes;
    this.pos = startBit;
    this.total = 8 * bytes.length;
  }
  get remaining() {
    return this.total - this.pos;
  }
  bit() {
    if (this.pos >= this.total) throw new Truncated();
    const b = (this.bytes[this.pos >> 3] >> (7 - (this.pos & 7))) & 1;
    this.pos += 1;
    return b;
  }
  /** u(n) for n <= 48 as a Number. */
  u(n) {
    if (n > this.remaining) throw new Truncated();
    let v = 0;
    for (let i = 0; i < n; i++) v = v * 2 + this.bit();
    return v;
  }
  /** u(n) as a BigInt (timestamps, model ids). */
  big(n) {
    if (n > this.remaining) throw new Truncated();
    let v = 0n;
    for (let i = 0; i < n; i++) v = (v << 1n) | BigInt(this.bit());
    return v;
  }
  ue() {
    let zeros = 0;
    while (this.bit() === 0) {
      zeros += 1;
      if (zeros > MAX_EG_ZEROS) {
        throw new WireFormatError("value out of range: exp-golomb code with too many leading zeros");
      }
    }
    return 2 ** zeros + this.u(zeros) - 1;
  }
  se() {
    return unzigzag(this.ue());
  }
  /** ar(s) (v1) or ar'(s) (v2): the state [A, N] is updated in place. */
  ar(state, tight) {
    const k = riceK(state, tight);
    let q = 0;
    while (q < RICE_ESCAPE && this.bit() === 1) q += 1;
    const u = q === RICE_ESCAPE ? this.ue() : q * 2 ** k + this.u(k);
    state[0] += u;
    state[1] += 1;
    if (state[1] >= RICE_RESET) {
      state[0] = Math.floor(state[0] / 2);
      state[1] = Math.floor(state[1] / 2);
    }
    return unzigzag(u);
  }
}

function unzigzag(code) {
  return code % 2 === 0 ? code / 2 : -(code + 1) / 2;
}

function riceK([a, n], tight) {
  let k = 0;
  if (tight) {
    while (16 * n * 2 ** k < 11 * a && k < RICE_MAX_K) k += 1;
  } else {
    while (n * 2 ** k < a && k < RICE_MAX_K) k += 1;
  }
  return k;
}

const fresh = (n) => Array.from({ length: n }, () => [4, 1]);
const copyStates = (states) => states.map(([a, n]) => [a, n]);

/**
 * The FAP predictor of a speaker model (SPEC 6.4): {numbers, weights, bias, shift}. predict()
 * returns the predicted quantised FAPs `numbers` of the frame's values `q`.
 */
export function predictFaps(predictor, q, numbers) {
  const index = new Map(predictor.numbers.map((n, i) => [n, i]));
  const shift = BigInt(predictor.shift);
  const half = 1n << (shift - 1n);
  return numbers.map((number) => {
    const i = index.get(number);
    let total = BigInt(predictor.bias[i]);
    const row = predictor.weights[i];
    for (let j = 0; j < row.length; j++) total += BigInt(row[j]) * BigInt(q[j]);
    const value = Number((total + half) >> shift); // BigInt >> floors
    const spec = FAP_BY_NUMBER.get(number);
    const low = spec.unidirectional ? 0 : -spec.iMax;
    return Math.min(Math.max(value, low), spec.iMax);
  });
}

function checkedPrediction(predictor, values, numbers) {
  if (!predictor) {
    throw new WireFormatError("value out of range: a v2 FAP section needs the speaker model's FAP predictor");
  }
  const unknown = numbers.find((n) => !predictor.numbers.includes(n));
  if (unknown !== undefined) throw new WireFormatError(`value out of range: FAP ${unknown} cannot be predicted`);
  if (predictor.weights[0].length !== values.length) {
    throw new WireFormatError("value out of range: the FAP predictor is of another model");
  }
  return predictFaps(predictor, values, numbers);
}

function readKeyFields(r) {
  const sequence = r.u(32);
  const timestampUs = r.big(56);
  const period = r.u(16);
  const modelId = r.big(64).toString(16).padStart(16, "0");
  const nAlpha = r.u(4);
  if (nAlpha < 1) throw new WireFormatError("value out of range: parameter count");
  if (period === 0) throw new WireFormatError("value out of range: period");
  return { sequence, timestampUs, period, modelId, nAlpha, confidence: r.u(8) };
}

/** A decoded key frame from its key fields (readKeyFields) and the rest. */
function keyFrame(f, rest) {
  const { sequence, timestampUs, period, confidence, modelId, nAlpha } = f;
  return { key: true, sequence, timestampUs, periodUs100: period, confidence, modelId, nAlpha, ...rest };
}

function readMask(r) {
  const numbers = [];
  for (let n = 1; n <= 68; n++) if (r.bit()) numbers.push(n);
  return numbers;
}

/** The checks made after the last field (SPEC section 3, item 3). */
function checkRanges(frame) {
  if (frame.values.some((v) => Math.abs(v) > MAX_ABS_VALUE)) {
    throw new WireFormatError("value out of range: parameter");
  }
  frame.fapNumbers.forEach((number, i) => {
    if (number < 3) throw new WireFormatError(`value out of range: FAP ${number} cannot be carried`);
    if (Math.abs(frame.faps[i]) > FAP_BY_NUMBER.get(number).iMax) {
      throw new WireFormatError(`value out of range: FAP ${number}`);
    }
  });
}

function checkTimestamp(timestampUs) {
  if (timestampUs < 0n || timestampUs > MAX_TIMESTAMP_US) throw new WireFormatError("value out of range: timestamp");
}

function decodeV1(r, state) {
  const key = r.bit() === 1;
  const hasFaps = r.bit() === 1;
  const confidenceFlag = r.bit() === 1;
  if (key) {
    if (!confidenceFlag) throw new WireFormatError("value out of range: key frames carry the confidence");
    const f = readKeyFields(r);
    const values = Array.from({ length: f.nAlpha + 6 }, () => r.se());
    let fapNumbers = [];
    let faps = [];
    if (hasFaps) {
      fapNumbers = readMask(r);
      if (fapNumbers.length === 0) throw new WireFormatError("value out of range: empty FAP mask");
      faps = fapNumbers.map(() => r.se());
    }
    const frame = keyFrame(f, { values, fapNumbers, faps, version: 1, secondOrder: [] });
    return { frame, state: { last: frame, rice: fresh(values.length), fapRice: fresh(faps.length) } };
  }
  if (!state || state.last.version !== 1) throw new StreamGapError("predicted frame without a key frame");
  const last = state.last;
  if (hasFaps !== last.fapNumbers.length > 0) {
    throw new StreamGapError("predicted frame does not match the key frame's FAP set");
  }
  const seqLow = r.u(6);
  const expected = (last.sequence + 1) % 2 ** 32;
  const want = expected % 64;
  if (seqLow !== want) {
    const lost = (((seqLow - want) % 64) + 64) % 64;
    throw new StreamGapError(`sequence gap: expected ${want} (mod 64), got ${seqLow}, ${lost} frames lost`, lost);
  }
  const deviation = r.se();
  const timestampUs = last.timestampUs + 100n * BigInt(last.periodUs100) + 1000n * BigInt(deviation);
  checkTimestamp(timestampUs);
  const confidence = confidenceFlag ? r.u(8) : last.confidence;
  const rice = copyStates(state.rice);
  const fapRice = copyStates(state.fapRice);
  const values = last.values.map((prev, j) => prev + r.ar(rice[j], false));
  const faps = last.faps.map((prev, j) => prev + r.ar(fapRice[j], false));
  const frame = { ...last, key: false, sequence: expected, timestampUs, confidence, values, faps };
  return { frame, state: { last: frame, rice, fapRice } };
}

function readSparse(r, n) {
  const count = r.ue();
  if (count > n) throw new WireFormatError("value out of range: FAP residual count");
  const out = new Array(n).fill(0);
  let index = -1;
  for (let i = 0; i < count; i++) {
    index += r.ue() + 1;
    if (index >= n) throw new WireFormatError("value out of range: FAP residual index");
    out[index] = r.se();
    if (out[index] === 0) throw new WireFormatError("value out of range: zero FAP residual");
  }
  return out;
}

function v2Predictions(state) {
  const { last, before } = state;
  if (!before) return last.values;
  return last.values.map((a, j) => (last.secondOrder[j] ? 2 * a - before.values[j] : a));
}

function decodeV2(r, state, predictor) {
  r.bit(); // the version bit, 0
  const key = r.bit() === 1;
  if (key) {
    const hasFaps = r.bit() === 1;
    const f = readKeyFields(r);
    const n = f.nAlpha + 6;
    const secondOrder = Array.from({ length: n }, () => r.bit() === 1);
    const values = Array.from({ length: n }, () => r.se());
    let fapNumbers = [];
    let faps = [];
    if (hasFaps) {
      if (r.bit() === 1) {
        if (!predictor) {
          throw new WireFormatError("value out of range: a v2 FAP section needs the speaker model's FAP predictor");
        }
        fapNumbers = [...predictor.numbers];
      } else {
        fapNumbers = readMask(r);
      }
      if (fapNumbers.length === 0) throw new WireFormatError("value out of range: empty FAP mask");
      if (fapNumbers[0] < 3) throw new WireFormatError(`value out of range: FAP ${fapNumbers[0]} cannot be carried`);
      const predicted = checkedPrediction(predictor, values, fapNumbers);
      const residuals = readSparse(r, fapNumbers.length);
      faps = predicted.map((p, i) => p + residuals[i]);
    }
    const frame = keyFrame(f, { values, fapNumbers, faps, version: 2, secondOrder });
    return { frame, state: { last: frame, rice: fresh(n), fapRice: [], before: null } };
  }
  if (!state || state.last.version !== 2) throw new StreamGapError("predicted frame without a key frame");
  const last = state.last;
  const seqLow = r.u(4);
  const expected = (last.sequence + 1) % 2 ** 32;
  const want = expected % 16;
  if (seqLow !== want) {
    const lost = (((seqLow - want) % 16) + 16) % 16;
    throw new StreamGapError(`sequence gap: expected ${want} (mod 16), got ${seqLow}, ${lost} frames lost`, lost);
  }
  const deviation = r.bit() === 1 ? r.se() : 0;
  const timestampUs = last.timestampUs + 100n * BigInt(last.periodUs100) + 1000n * BigInt(deviation);
  checkTimestamp(timestampUs);
  const confidence = r.bit() === 1 ? r.u(8) : last.confidence;
  const rice = copyStates(state.rice);
  const values = v2Predictions(state).map((p, j) => p + r.ar(rice[j], true));
  let faps = [];
  if (last.fapNumbers.length) {
    const predicted = checkedPrediction(predictor, values, last.fapNumbers);
    const lastPredicted = predictFaps(predictor, last.values, last.fapNumbers);
    const changes = readSparse(r, last.fapNumbers.length);
    faps = predicted.map((p, i) => p + (last.faps[i] - lastPredicted[i]) + changes[i]);
  }
  const frame = { ...last, key: false, sequence: expected, timestampUs, confidence, values, faps };
  return { frame, state: { last: frame, rice, fapRice: [], before: last } };
}

/**
 * Decode one frame of either version (byte 0 tells, SPEC 6.1).
 *
 * @param {Uint8Array} data the frame
 * @param {object|null} state what the previous call returned (null: none)
 * @param {{predictor?: object}} options the speaker model's FAP predictor (v2 FAP sections)
 * @returns {{frame: object, state: object}}
 * @throws {WireFormatError} with exactly one of SPEC section 3's messages
 */
export function decodeFrame(data, state, { predictor = null } = {}) {
  if (data.length === 0) throw new WireFormatError("truncated frame");
  if (data.length > MAX_FRAME_BYTES) {
    throw new WireFormatError(`length mismatch: ${data.length} bytes exceeds the ${MAX_FRAME_BYTES}-byte limit`);
  }
  const version2 = data[0] >> 7 === 0;
  if (!version2) {
    if (data[0] >> 4 !== 0xf) throw new WireFormatError(`bad magic 0x${data[0].toString(16).padStart(2, "0")}`);
    if ((data[0] & 0x0f) !== 1) throw new WireFormatError(`unknown version ${data[0] & 0x0f}`);
  }
  const r = new BitReader(data, version2 ? 0 : 8);
  let out;
  try {
    out = version2 ? decodeV2(r, state, predictor) : decodeV1(r, state);
    checkRanges(out.frame);
  } catch (error) {
    if (error instanceof Truncated) throw new WireFormatError("truncated frame");
    throw error;
  }
  const left = r.remaining;
  if (left >= 8 || r.u(left) !== 0) {
    throw new WireFormatError(`length mismatch: ${data.length} bytes, frame ends earlier`);
  }
  return out;
}

/** The frame's values in cm and radians (SPEC 9.4): {alpha, translation, rotation}. */
export function dequantise(values, steps) {
  const scaled = values.map((q, j) => q * steps[j]);
  const k = scaled.length - 6;
  return { alpha: scaled.slice(0, k), translation: scaled.slice(k, k + 3), rotation: scaled.slice(k + 3) };
}
