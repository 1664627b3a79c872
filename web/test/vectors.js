// The released vectors (tests/vectors/), read by the node tests.
import { readFileSync } from "node:fs";
import { fileURLToPath } from "node:url";

export const VECTORS_DIR = fileURLToPath(new URL("../../tests/vectors/", import.meta.url));

/** A vectors file, parsed. */
export function vectors(name) {
  return JSON.parse(readFileSync(VECTORS_DIR + name, "utf8"));
}

export { fromHex, toHex } from "../src/sframe.js";
