// What the JavaScript side makes of a speaker model, as JSON on stdout, for the Python tests
// (tests/web/): node web/tools/probe.mjs <artifact> [<alpha,...>]
import { readFileSync } from "node:fs";

import { derivedPredictor, derivedSteps, loadModel } from "../src/artifact.js";

const [file] = process.argv.slice(2);
const model = await loadModel(new Uint8Array(readFileSync(file)));
const out = {
  versionId: model.versionId,
  nPoints: model.nPoints,
  nParams: model.nParams,
  steps: model.contract.steps,
  derivedSteps: derivedSteps(model),
  derivedPredictor: derivedPredictor(model, model.contract),
};
process.stdout.write(JSON.stringify(out));
