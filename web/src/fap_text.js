// The text formats of FAPs (proto/SPEC.md section 8): .fap files and FAP stream messages.
// Pure: text in, values out.

export class FapFileError extends Error {
  get name() {
    return "FapFileError";
  }
}

const VERSIONS = ["2.0", "2.1", "2.2"];
const N_FAPS = 68;
export const MAX_STREAM_FRAME_CHARS = 4096;
const NUMBER = /^[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?$/;

function number(token) {
  if (!NUMBER.test(token)) return null;
  return Number(token);
}

/** Round half to even (SPEC 8.1: a value written with a fraction). */
function roundHalfEven(x) {
  const f = Math.floor(x);
  const d = x - f;
  if (d > 0.5) return f + 1;
  if (d < 0.5) return f;
  return f % 2 === 0 ? f : f + 1;
}

function integer(token, line, what) {
  const value = number(token);
  if (value === null) throw new FapFileError(`line ${line}: ${what} '${token}' is not a number`);
  if (!Number.isFinite(value)) throw new FapFileError(`line ${line}: ${what} '${token}' is not a finite number`);
  return /^[+-]?[0-9]+$/.test(token) ? Number(token) : roundHalfEven(value);
}

/** Python's str of a float, for the frame-rate messages: 25 -> "25", 0 -> "0". */
function tokens(raw) {
  return raw.split(/[ \t\r\n\f\v]+/).filter((t) => t.length);
}

/**
 * Parse the text of a .fap file: {version, name, fps, nFramesDeclared, frames: [{number, values
 * (Map FAP -> value), viseme, expression}]}.
 * @throws {FapFileError} "line N: <reason>"
 */
export function parseFap(text) {
  const lines = [];
  text.split(/\r\n|\n|\r/).forEach((raw, i) => {
    if (raw.trim() && !raw.trimStart().startsWith("#")) lines.push([i + 1, tokens(raw)]);
  });
  if (!lines.length) throw new FapFileError("line 1: no header (version name fps nframes)");
  const [headerLine, header] = lines[0];
  if (header.length < 3) {
    throw new FapFileError(`line ${headerLine}: header needs 'version name fps nframes', got ${header.length} tokens`);
  }
  const version = header[0];
  if (!VERSIONS.includes(version)) {
    throw new FapFileError(`line ${headerLine}: unsupported version ${version} (expected 2.0, 2.1 or 2.2)`);
  }
  const fps = number(header[header.length - 2]);
  if (fps === null) throw new FapFileError(`line ${headerLine}: frame rate '${header[header.length - 2]}' is not a number`);
  if (!(fps > 0 && fps < 10000)) {
    throw new FapFileError(`line ${headerLine}: frame rate must be positive, got ${header[header.length - 2]}`);
  }
  const declared = integer(header[header.length - 1], headerLine, "frame count");
  if (declared < 0) throw new FapFileError(`line ${headerLine}: frame count must not be negative`);
  const name = header.slice(1, -2).join(" ");
  const frames = [];
  const body = lines.slice(1);
  for (let k = 0; k < body.length; k += 2) {
    const [maskLine, maskTokens] = body[k];
    if (![N_FAPS, N_FAPS + 1].includes(maskTokens.length) || maskTokens.some((t) => t !== "0" && t !== "1")) {
      throw new FapFileError(`line ${maskLine}: mask needs ${N_FAPS} tokens of 0 or 1, got ${maskTokens.length} tokens`);
    }
    const mask = [];
    maskTokens.slice(0, N_FAPS).forEach((t, i) => t === "1" && mask.push(i + 1));
    if (k + 1 >= body.length) break;
    frames.push(parseValues(body[k + 1][0], body[k + 1][1], mask));
  }
  return { version, name, fps, nFramesDeclared: declared, frames };
}

function parseValues(line, toks, mask) {
  if (!toks.length) throw new FapFileError(`line ${line}: value line is empty`);
  const frameNumber = integer(toks[0], line, "frame number");
  const values = toks.slice(1);
  const lowLevel = mask.filter((n) => n >= 3);
  const fixed = lowLevel.length + (mask.includes(2) ? 6 : 0);
  let visemeTokens = 0;
  if (mask.includes(1)) {
    if (values.length === fixed + 4) visemeTokens = 4;
    else if (values.length === fixed + 1) visemeTokens = 1;
    else {
      throw new FapFileError(
        `line ${line}: expected ${fixed + 4} (or ${fixed + 1}) values for the masked FAPs, got ${values.length}`,
      );
    }
  } else if (values.length !== fixed) {
    throw new FapFileError(`line ${line}: expected ${fixed} values for the masked FAPs, got ${values.length}`);
  }
  let pos = 0;
  let viseme = null;
  let expression = null;
  if (visemeTokens) {
    viseme = values.slice(0, visemeTokens).map((t) => integer(t, line, "FAP 1 value"));
    pos = visemeTokens;
  }
  if (mask.includes(2)) {
    expression = values.slice(pos, pos + 6).map((t) => integer(t, line, "FAP 2 value"));
    pos += 6;
  }
  const parsed = new Map(lowLevel.map((n, i) => [n, integer(values[pos + i], line, `FAP ${n} value`)]));
  return { number: frameNumber, values: parsed, viseme, expression };
}

function pythonFloat(x) {
  return Number.isInteger(x) ? `${x}.0` : `${x}`;
}

/**
 * Parse one FAP stream message (SPEC 8.2): {frame, fps, timestampUs} (fps and timestampUs null
 * when the sender gave no timing line).
 */
export function parseStreamFrame(text, { defaultFps = 25 } = {}) {
  if (text.length > MAX_STREAM_FRAME_CHARS) {
    throw new FapFileError(`line 1: a FAP stream message is at most ${MAX_STREAM_FRAME_CHARS} characters`);
  }
  let fps = null;
  let timestampUs = null;
  text.split(/\r\n|\n|\r/).forEach((raw, index) => {
    const line = index + 1;
    const toks = tokens(raw);
    if (toks[0] !== "#" || toks[1] !== "facecodec") return;
    for (const token of toks.slice(2)) {
      const at = token.indexOf("=");
      const key = at < 0 ? token : token.slice(0, at);
      const value = at < 0 ? "" : token.slice(at + 1);
      if (key === "fps") {
        fps = number(value);
        if (fps === null) throw new FapFileError(`line ${line}: ${key} '${value}' is not a number`);
      } else if (key === "timestamp_us") {
        if (!/^-?[0-9]+$/.test(value)) throw new FapFileError(`line ${line}: ${key} '${value}' is not a number`);
        timestampUs = BigInt(value);
      }
    }
    if (fps !== null && !(fps > 0 && fps < 10000)) {
      throw new FapFileError(`line ${line}: frame rate must be positive, got ${pythonFloat(fps)}`);
    }
    if (timestampUs !== null && !(timestampUs >= 0n && timestampUs < 1n << 56n)) {
      throw new FapFileError(`line ${line}: timestamp_us out of range`);
    }
  });
  const parsed = parseFap(`2.1 stream ${fps ?? defaultFps} 1\n${text}`);
  if (parsed.frames.length !== 1) {
    throw new FapFileError(`line 2: a FAP stream message holds one frame, got ${parsed.frames.length}`);
  }
  return { frame: parsed.frames[0], fps, timestampUs };
}

/** The FAP stream's frame numbers (SPEC 8.2): number(captureUs) for each frame in order. */
export class StreamNumbering {
  constructor(fps) {
    this.fps = fps;
    this.firstUs = null;
    this.previous = -1;
  }
  number(captureUs) {
    if (this.firstUs === null) this.firstUs = captureUs;
    const nominal = Math.floor(((captureUs - this.firstUs) * this.fps) / 1e6 + 0.5);
    this.previous = Math.max(this.previous + 1, nominal);
    return this.previous;
  }
}

/** The contiguous frames of a file written from numbered stream frames (SPEC 8.2). */
export function framesAtFrameRate(frames, { maxGap = 250 } = {}) {
  const out = [];
  let last = null;
  for (const frame of frames) {
    if (last !== null && frame.number <= last) continue;
    if (last !== null && out.length) {
      const gap = frame.number - last - 1;
      const held = out[out.length - 1];
      for (let i = 0; i < (gap <= maxGap ? gap : 0); i++) out.push({ ...held, number: out.length });
    }
    out.push({ ...frame, number: out.length });
    last = frame.number;
  }
  return out;
}
