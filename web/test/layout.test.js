import assert from "node:assert/strict";
import { test } from "node:test";

import { layoutCells, renderDownscale } from "../src/layout.js";

test("the layout is decoder/layout.py's", () => {
  // Values of decoder.layout.layout_cells (tests/decoder/test_layout.py's cases).
  assert.deepEqual(layoutCells(1), [{ x: 160, y: 0, width: 960, height: 720 }]);
  assert.deepEqual(layoutCells(2)[1], { x: 640, y: 120, width: 640, height: 480 });
  assert.equal(layoutCells(16).length, 16);
  assert.deepEqual(layoutCells(16)[0], { x: 40, y: 0, width: 240, height: 180 });
  assert.equal(renderDownscale(16, { source: [640, 480] }), 2);
  assert.equal(renderDownscale(2, { source: [640, 480] }), 1);
});
