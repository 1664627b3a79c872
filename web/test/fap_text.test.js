// The released text-format vectors (tests/vectors/fap/) and the FAP table against the SPEC's.
import assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import { test } from "node:test";

import { FAP_TABLE } from "../src/fap_table.js";
import { FapFileError, framesAtFrameRate, parseFap, parseStreamFrame, StreamNumbering } from "../src/fap_text.js";
import { vectors, VECTORS_DIR } from "./vectors.js";

const doc = vectors("fap/vectors.json");

const frameJson = (f) => ({
  number: f.number,
  values: Object.fromEntries([...f.values].map(([k, v]) => [String(k), v])),
  viseme: f.viseme,
  expression: f.expression,
});

function expectError(fn, expected) {
  assert.throws(fn, (e) => e instanceof FapFileError && `${e.name}: ${e.message}` === expected);
}

for (const c of doc.files) {
  test(`file ${c.name}`, () => {
    if (c.error) return expectError(() => parseFap(c.text), c.error);
    const parsed = parseFap(c.text);
    assert.deepEqual(
      { version: parsed.version, name: parsed.name, fps: parsed.fps, n_frames_declared: parsed.nFramesDeclared },
      { version: c.parsed.version, name: c.parsed.name, fps: c.parsed.fps, n_frames_declared: c.parsed.n_frames_declared },
    );
    assert.deepEqual(parsed.frames.map(frameJson), c.parsed.frames);
  });
}

for (const c of doc.stream) {
  test(`stream message ${c.name}`, () => {
    if (c.error) return expectError(() => parseStreamFrame(c.text), c.error);
    const parsed = parseStreamFrame(c.text);
    assert.equal(parsed.fps, c.parsed.fps);
    assert.equal(parsed.timestampUs === null ? null : Number(parsed.timestampUs), c.parsed.timestamp_us);
    assert.deepEqual(frameJson(parsed.frame), c.parsed.frame);
  });
}

for (const c of doc.numbering) {
  test(`numbering ${c.name}`, () => {
    const numbering = new StreamNumbering(c.fps);
    assert.deepEqual(c.capture_us.map((t) => numbering.number(t)), c.numbers);
  });
}

for (const c of doc.contiguous) {
  test(`file from a stream ${c.name}`, () => {
    const frames = c.numbers.map((number, i) => ({ number, values: new Map([[3, c.values[i]]]) }));
    const out = framesAtFrameRate(frames, { maxGap: c.max_gap });
    assert.deepEqual(out.map((f) => f.values.get(3)), c.file_values);
    assert.deepEqual(out.map((f) => f.number), [...out.keys()]);
  });
}

test("the FAP table is the SPEC's section 2.1", () => {
  const spec = readFileSync(VECTORS_DIR + "../../proto/SPEC.md", "utf8");
  const rows = [...spec.matchAll(/^\| (\d+) \| (\w+) \| ([-A-Z]+) \| (yes|no) \| (\d+) \| (\d+) \|$/gm)].map((m) => [
    Number(m[1]),
    m[2],
    m[3],
    m[4] === "yes",
    Number(m[5]),
    Number(m[6]),
  ]);
  assert.equal(rows.length, 68);
  assert.deepEqual(FAP_TABLE, rows);
});
