// The speaker-model artifact (proto/SPEC.md section 9.2-9.4): a zip of manifest.json and .npy
// arrays, its version id, and the contract that turns wire integers into cm and radians.
// Untrusted bytes are parsed, never executed: JSON and .npy only, every size bounded.

import { FAP_BY_NUMBER } from "./fap_table.js";

export const FORMAT_NAME = "facecodec-speaker-model";
export const MAX_ARTIFACT_BYTES = 512 * 1024 * 1024;
const DTYPES = {
  "<f8": [Float64Array, 8],
  "<f4": [Float32Array, 4],
  "<i4": [Int32Array, 4],
  "<i8": [BigInt64Array, 8],
  "|u1": [Uint8Array, 1],
  "|b1": [Uint8Array, 1],
};

export class ArtifactError extends Error {
  get name() {
    return "ArtifactError";
  }
}

const u16 = (b, at) => b[at] | (b[at + 1] << 8);
const u32 = (b, at) => (b[at] | (b[at + 1] << 8) | (b[at + 2] << 16) | (b[at + 3] << 24)) >>> 0;

async function inflateRaw(bytes, expected) {
  const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("deflate-raw"));
  const reader = stream.getReader();
  const out = new Uint8Array(expected);
  let at = 0;
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    if (at + value.length > expected) {
      await reader.cancel();
      throw new ArtifactError("artifact: a member is larger than declared");
    }
    out.set(value, at);
    at += value.length;
  }
  if (at !== expected) throw new ArtifactError("artifact: a member is shorter than declared");
  return out;
}

/** The members of a zip file: name -> Uint8Array (stored or deflated members only). */
export async function readZip(bytes, { maxBytes = MAX_ARTIFACT_BYTES } = {}) {
  let end = -1;
  for (let i = bytes.length - 22; i >= Math.max(0, bytes.length - 22 - 65535); i--) {
    if (u32(bytes, i) === 0x06054b50) {
      end = i;
      break;
    }
  }
  if (end < 0) throw new ArtifactError("artifact: not a zip file");
  const count = u16(bytes, end + 10);
  let at = u32(bytes, end + 16);
  const members = new Map();
  let budget = maxBytes;
  const decoder = new TextDecoder("utf-8", { fatal: true });
  for (let k = 0; k < count; k++) {
    if (at + 46 > bytes.length || u32(bytes, at) !== 0x02014b50) throw new ArtifactError("artifact: corrupt central directory");
    const method = u16(bytes, at + 10);
    const packed = u32(bytes, at + 20);
    const size = u32(bytes, at + 24);
    const nameLength = u16(bytes, at + 28);
    const extra = u16(bytes, at + 30);
    const comment = u16(bytes, at + 32);
    const local = u32(bytes, at + 42);
    const name = decoder.decode(bytes.subarray(at + 46, at + 46 + nameLength));
    at += 46 + nameLength + extra + comment;
    if (size > budget) throw new ArtifactError(`artifact: member ${name} is too large (${size} bytes)`);
    if (local + 30 > bytes.length || u32(bytes, local) !== 0x04034b50) throw new ArtifactError(`artifact: member ${name} is corrupt`);
    const start = local + 30 + u16(bytes, local + 26) + u16(bytes, local + 28);
    if (start + packed > bytes.length) throw new ArtifactError(`artifact: member ${name} is cut short`);
    const data = bytes.subarray(start, start + packed);
    if (method === 0) {
      if (packed !== size) throw new ArtifactError(`artifact: member ${name} is corrupt`);
      members.set(name, data);
    } else if (method === 8) {
      members.set(name, await inflateRaw(data, size));
    } else {
      throw new ArtifactError(`artifact: member ${name} uses compression method ${method}`);
    }
    budget -= size;
  }
  return members;
}

/** One .npy array: {dtype, shape, data (a typed array, C order), raw (the data bytes)}. */
export function parseNpy(bytes, what) {
  const magic = [0x93, 0x4e, 0x55, 0x4d, 0x50, 0x59];
  if (bytes.length < 10 || !magic.every((b, i) => bytes[i] === b)) throw new ArtifactError(`artifact: array ${what} is not a valid .npy (magic)`);
  const major = bytes[6];
  const headerLength = major === 1 ? u16(bytes, 8) : major === 2 || major === 3 ? u32(bytes, 8) : -1;
  if (headerLength < 0) throw new ArtifactError(`artifact: array ${what} is not a valid .npy (version ${major})`);
  const offset = (major === 1 ? 10 : 12) + headerLength;
  const header = new TextDecoder("latin1").decode(bytes.subarray(major === 1 ? 10 : 12, offset));
  const descr = /'descr':\s*'([^']+)'/.exec(header);
  const fortran = /'fortran_order':\s*(True|False)/.exec(header);
  const shapeText = /'shape':\s*\(([^)]*)\)/.exec(header);
  if (!descr || !fortran || !shapeText) throw new ArtifactError(`artifact: array ${what} is not a valid .npy (header)`);
  const dtype = descr[1];
  if (!(dtype in DTYPES)) throw new ArtifactError(`artifact: array ${what} is not a valid .npy (dtype ${dtype} is not allowed)`);
  const shape = shapeText[1].split(",").map((t) => t.trim()).filter((t) => t.length).map(Number);
  if (shape.some((n) => !Number.isInteger(n) || n < 0)) throw new ArtifactError(`artifact: array ${what}: bad shape`);
  const [Type, itemSize] = DTYPES[dtype];
  const count = shape.reduce((a, b) => a * b, 1);
  if (count * itemSize !== bytes.length - offset) throw new ArtifactError(`artifact: array ${what}: data length does not match its shape`);
  const raw = bytes.slice(offset);
  let data = new Type(raw.buffer, 0, count);
  if (fortran[1] === "True" && shape.length > 1) data = toCOrder(data, shape);
  return { dtype, shape, data, raw };
}

function toCOrder(data, shape) {
  const out = new data.constructor(data.length);
  const n = shape.length;
  const index = new Array(n).fill(0);
  for (let c = 0; c < data.length; c++) {
    let f = 0;
    let stride = 1;
    for (let d = 0; d < n; d++) {
      f += index[d] * stride;
      stride *= shape[d];
    }
    out[c] = data[f];
    for (let d = n - 1; d >= 0; d--) {
      if (++index[d] < shape[d]) break;
      index[d] = 0;
    }
  }
  return out;
}

/** The manifest's text without whitespace outside strings (SPEC 9.3). */
function minified(text) {
  let out = "";
  let inString = false;
  let escaped = false;
  for (const ch of text) {
    if (inString) {
      out += ch;
      if (escaped) escaped = false;
      else if (ch === "\\") escaped = true;
      else if (ch === '"') inString = false;
    } else if (!" \t\n\r".includes(ch)) {
      out += ch;
      if (ch === '"') inString = true;
    }
  }
  return out;
}

/** The version id (SPEC 9.3) of a manifest's text and its arrays (name -> parsed .npy). */
export async function versionId(manifestText, arrays) {
  const canonical = minified(manifestText).replace(/,"model_version":"[0-9a-f]{64}"/, "");
  const encoder = new TextEncoder();
  const parts = [encoder.encode(canonical)];
  const names = [...arrays.keys()].sort((a, b) => (a < b ? -1 : a > b ? 1 : 0));
  for (const name of names) {
    const a = arrays.get(name);
    parts.push(encoder.encode(JSON.stringify([name, a.dtype, a.shape])), a.raw);
  }
  const all = new Uint8Array(parts.reduce((n, p) => n + p.length, 0));
  let at = 0;
  for (const p of parts) {
    all.set(p, at);
    at += p.length;
  }
  const digest = new Uint8Array(await globalThis.crypto.subtle.digest("SHA-256", all));
  return Array.from(digest, (b) => b.toString(16).padStart(2, "0")).join("");
}

/**
 * Parse and verify an artifact: {manifest, arrays, versionId, contract, groups, featurePoints,
 * nPoints, nParams}. Throws ArtifactError naming what is wrong.
 */
export async function loadModel(bytes, { maxBytes = MAX_ARTIFACT_BYTES } = {}) {
  if (bytes.length > maxBytes) throw new ArtifactError(`artifact: ${bytes.length} bytes exceeds the limit of ${maxBytes}`);
  const members = await readZip(bytes, { maxBytes });
  const text = members.get("manifest.json");
  if (!text) throw new ArtifactError("artifact: missing member manifest.json");
  const manifestText = new TextDecoder("utf-8", { fatal: true }).decode(text);
  let manifest;
  try {
    manifest = JSON.parse(manifestText);
  } catch (e) {
    throw new ArtifactError(`artifact: manifest.json is not valid JSON (${e.message})`);
  }
  if (manifest.format !== FORMAT_NAME) throw new ArtifactError(`artifact: format is ${JSON.stringify(manifest.format)}, expected '${FORMAT_NAME}'`);
  if (![1, 2].includes(manifest.format_version)) throw new ArtifactError(`artifact: unsupported format_version ${manifest.format_version}`);
  if (manifest.units !== "cm") throw new ArtifactError(`artifact: units must be 'cm', got ${JSON.stringify(manifest.units)}`);
  const arrays = new Map();
  for (const [name, spec] of Object.entries(manifest.arrays ?? {})) {
    if (!/^[A-Za-z0-9_.-]+$/.test(name)) throw new ArtifactError(`artifact: bad array name ${name}`);
    const member = members.get(`arrays/${name}.npy`);
    if (!member) throw new ArtifactError(`artifact: missing member arrays/${name}.npy`);
    const array = parseNpy(member, name);
    if (spec.dtype !== array.dtype || JSON.stringify(spec.shape) !== JSON.stringify(array.shape)) {
      throw new ArtifactError(`artifact: array ${name} does not match its manifest entry`);
    }
    arrays.set(name, array);
  }
  const id = await versionId(manifestText, arrays);
  if (id !== manifest.model_version) {
    throw new ArtifactError(`artifact: content hash mismatch (manifest says '${manifest.model_version}', content is ${id})`);
  }
  for (const name of ["X0", "M_X", "uv", "triangles", "alpha_training"]) {
    if (!arrays.has(name)) throw new ArtifactError(`artifact: missing field or array '${name}'`);
  }
  const nPoints = manifest.points.length;
  const nParams = manifest.parameters.length;
  const groups = {};
  const featurePoints = {};
  manifest.points.forEach((p, i) => {
    for (const g of p.groups) (groups[g] ??= []).push(i);
    if (p.feature_point !== null && p.feature_point !== undefined) featurePoints[p.feature_point] = i;
  });
  const model = { manifest, arrays, versionId: id, groups, featurePoints, nPoints, nParams };
  model.contract = manifest.format_version >= 2 ? manifest.contract : format1Contract(model);
  if (!model.contract || model.contract.steps.length !== nParams + 6) throw new ArtifactError("artifact: the contract's steps do not fit the model");
  return model;
}

/** Steps derived from a model's geometry (SPEC 9.4, format 1 artifacts without wire.steps). */
export function derivedSteps(model) {
  const X0 = model.arrays.get("X0").data;
  const MX = model.arrays.get("M_X").data;
  const n = model.nPoints;
  const k = model.nParams;
  const steps = [];
  for (let j = 0; j < k; j++) {
    let sum = 0;
    for (let i = 0; i < n; i++) {
      let length2 = 0;
      for (let c = 0; c < 3; c++) length2 += MX[(i * 3 + c) * k + j] ** 2;
      sum += length2;
    }
    const rms = Math.sqrt(sum / n);
    steps.push((0.004 * Math.sqrt(12 / k)) / Math.max(rms, 1e-9));
  }
  let radius2 = 0;
  for (let i = 0; i < n; i++) radius2 += X0[3 * i] ** 2 + X0[3 * i + 1] ** 2 + X0[3 * i + 2] ** 2;
  const rotation = 0.002 * Math.sqrt(6 / Math.max(radius2 / n, 1e-9));
  steps.push(0.004, 0.004, 0.004, rotation, rotation, rotation);
  return steps.map((s) => {
    const e = Math.floor(Math.log10(s)) - 2;
    return Math.floor(s / 10 ** e) * 10 ** e;
  });
}

function format1Contract(model) {
  const metadata = model.manifest.metadata ?? {};
  const k = model.nParams;
  const wire = metadata.wire ?? {};
  const steps = Array.isArray(wire.steps) && wire.steps.length === k + 6 ? wire.steps : derivedSteps(model);
  const contract = {
    neutral_alpha: metadata.neutral_alpha ?? new Array(k).fill(0),
    neutral_pose: metadata.neutral_pose ?? [0, -2, 28, 0, 0, 0],
    steps,
    pose_std: metadata.pose_std ?? null,
    fap_predictor: wire.fap_predictor ?? null,
  };
  if (!contract.fap_predictor) contract.fap_predictor = derivedPredictor(model, contract);
  return contract;
}

// SPEC 9.4's table: FAP -> [feature point, head axis, sign, FAPU].
const DISPLACEMENT = {
  3: ["2.1", "y", -1, "MNS"], 4: ["2.2", "y", -1, "MNS"], 5: ["2.3", "y", 1, "MNS"], 6: ["2.4", "x", 1, "MW"],
  7: ["2.5", "x", -1, "MW"], 8: ["2.6", "y", -1, "MNS"], 9: ["2.7", "y", -1, "MNS"], 10: ["2.8", "y", 1, "MNS"],
  11: ["2.9", "y", 1, "MNS"], 12: ["2.4", "y", 1, "MNS"], 13: ["2.5", "y", 1, "MNS"], 14: ["2.1", "z", 1, "MNS"],
  15: ["2.1", "x", -1, "MW"], 16: ["2.3", "z", 1, "MNS"], 17: ["2.2", "z", 1, "MNS"], 18: ["2.10", "y", 1, "MNS"],
  51: ["8.1", "y", -1, "MNS"], 52: ["8.2", "y", 1, "MNS"], 53: ["8.3", "x", 1, "MW"], 54: ["8.4", "x", -1, "MW"],
  55: ["8.5", "y", -1, "MNS"], 56: ["8.6", "y", -1, "MNS"], 57: ["8.7", "y", 1, "MNS"], 58: ["8.8", "y", 1, "MNS"],
  59: ["8.3", "y", 1, "MNS"], 60: ["8.4", "y", 1, "MNS"],
};
const AXIS = { x: [0, 1], y: [1, -1], z: [2, -1] };

function roundHalfEven(x) {
  const f = Math.floor(x);
  const d = x - f;
  return d > 0.5 ? f + 1 : d < 0.5 ? f : f % 2 === 0 ? f : f + 1;
}

/** The FAP predictor derived for a model that stores none (SPEC 9.4); null when a FAPU is missing. */
export function derivedPredictor(model, contract) {
  const X0 = model.arrays.get("X0").data;
  const MX = model.arrays.get("M_X").data;
  const k = model.nParams;
  const an = contract.neutral_alpha;
  const fp = model.featurePoints;
  const neutral = (i, c) => X0[3 * i + c] + an.reduce((s, a, j) => s + MX[(3 * i + c) * k + j] * a, 0);
  const mpeg = (label) => (label in fp ? [neutral(fp[label], 0), -neutral(fp[label], 1), -neutral(fp[label], 2)] : null);
  const pairs = { MNS0: ["9.15", "2.2", 1], MW0: ["8.3", "8.4", 0], ENS0: ["3.5", "9.15", 1], ES0: ["3.5", "3.6", 0], IRISD0: ["3.1", "3.3", 1] };
  const fapu = {};
  for (const [name, [a, b, axis]] of Object.entries(pairs)) {
    const pa = mpeg(a);
    const pb = mpeg(b);
    if (pa && pb) fapu[name] = pa[axis] - pb[axis];
  }
  Object.assign(fapu, model.manifest.fapu_cm ?? {});
  if (Object.keys(pairs).some((name) => !(fapu[name] > 0))) return null;
  const rows = new Map();
  const steps = contract.steps;
  for (const [numberText, [label, axis, sign, unit]] of Object.entries(DISPLACEMENT)) {
    if (!(label in fp)) continue;
    const number = Number(numberText);
    const qp = FAP_BY_NUMBER.get(number).qp;
    const [c, factor] = AXIS[axis];
    const scale = (sign * factor * 1024) / fapu[`${unit}0`];
    const m = Array.from({ length: k }, (_, j) => scale * MX[(3 * fp[label] + c) * k + j]);
    const row = [...m.map((v, j) => (v * steps[j]) / qp), 0, 0, 0, 0, 0, 0];
    const bias = -m.reduce((s, v, j) => s + v * an[j], 0) / qp;
    rows.set(number, [row, bias]);
  }
  const jacobian = [1, -1, -1];
  [48, 49, 50].forEach((number, i) => {
    const row = new Array(k + 6).fill(0);
    row[k + 3 + i] = (jacobian[i] * steps[k + 3 + i]) / (1e-5 * FAP_BY_NUMBER.get(number).qp);
    rows.set(number, [row, 0]);
  });
  const numbers = [...rows.keys()].sort((a, b) => a - b);
  return {
    numbers,
    weights: numbers.map((n) => rows.get(n)[0].map((w) => roundHalfEven(w * 65536))),
    bias: numbers.map((n) => roundHalfEven(rows.get(n)[1] * 65536)),
    shift: 16,
  };
}
