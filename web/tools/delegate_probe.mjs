// The JavaScript delegate's CPU side for a model and parameters, as JSON on stdout, for the
// Python tests (tests/web/): node web/tools/delegate_probe.mjs <artifact> <alpha,...> [downscale]
import { readFileSync } from "node:fs";

import { loadModel } from "../src/artifact.js";
import { Delegate } from "../src/delegate.js";

const [file, alphaText, downscaleText = "1"] = process.argv.slice(2);
const model = await loadModel(new Uint8Array(readFileSync(file)));
const delegate = new Delegate(model, { downscale: Number(downscaleText) });
const alpha = alphaText.split(",").map(Number);
const positions = delegate.shape(alpha);
const texture = delegate.texture(alpha);
process.stdout.write(
  JSON.stringify({
    slot: delegate.slotName,
    textureSize: delegate.textureSize,
    positions: Array.from(positions),
    uv: Array.from(delegate.uv),
    triangles: Array.from(delegate.triangles),
    edges: delegate.edges,
    texture: texture ? Buffer.from(texture).toString("base64") : null,
  }),
);
