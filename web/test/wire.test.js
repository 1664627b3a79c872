// Every released wire vector (v1, v2, both sets each) through the JavaScript decoder.
import assert from "node:assert/strict";
import { test } from "node:test";

import { decodeFrame } from "../src/wire.js";
import { fromHex, vectors } from "./vectors.js";

const FILES = ["v1/vectors.json", "v1/extended.json", "v2/vectors.json", "v2/extended.json"];

/** The decoded frame in the vectors' form (the fields the file gives). */
function asReleased(frame, expected) {
  const all = {
    key: frame.key,
    sequence: frame.sequence,
    timestamp_us: Number(frame.timestampUs),
    period_100us: frame.periodUs100,
    confidence: frame.confidence,
    model_id: frame.modelId,
    values: frame.values,
    n_alpha: frame.nAlpha,
    fap_numbers: frame.fapNumbers,
    faps: frame.faps,
    version: frame.version,
    second_order: frame.secondOrder,
  };
  return Object.fromEntries(Object.keys(expected).map((k) => [k, all[k]]));
}

for (const file of FILES) {
  const doc = vectors(file);
  const filePredictor = doc.fap_predictor ?? null;
  for (const c of doc.frames) {
    test(`${file} ${c.name} decodes to its values`, () => {
      let state = null;
      c.frames.forEach((hex, i) => {
        const out = decodeFrame(fromHex(hex), state, { predictor: filePredictor });
        assert.deepEqual(asReleased(out.frame, c.decoded[i]), c.decoded[i], `frame ${i}`);
        state = out.state;
      });
    });
  }
  for (const c of doc.errors) {
    test(`${file} ${c.name} gives its exact error`, () => {
      const given = c.predictor;
      const predictor = given === true || given === undefined ? filePredictor : given === false ? null : given;
      let state = null;
      let error = null;
      c.frames.forEach((hex, i) => {
        try {
          state = decodeFrame(fromHex(hex), state, { predictor }).state;
        } catch (e) {
          assert.equal(i, c.frames.length - 1, `${c.name}: failed at frame ${i} of ${c.frames.length}: ${e}`);
          error = e;
        }
      });
      assert.ok(error, `${c.name}: decoded without an error`);
      assert.equal(`${error.name}: ${error.message}`, c.error);
    });
  }
}

test("a refused frame leaves the state as it was", () => {
  const doc = vectors("v1/vectors.json");
  const run = doc.frames.find((c) => c.name === "spec-4.2-predicted");
  const key = decodeFrame(fromHex(run.frames[0]), null);
  const before = JSON.stringify(key.state, (_, v) => (typeof v === "bigint" ? v.toString() : v));
  assert.throws(() => decodeFrame(fromHex(run.frames[1] + "00"), key.state), /length mismatch/);
  assert.equal(JSON.stringify(key.state, (_, v) => (typeof v === "bigint" ? v.toString() : v)), before);
  assert.equal(decodeFrame(fromHex(run.frames[1]), key.state).frame.sequence, 1001);
});
