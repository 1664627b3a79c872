// The released vectors (tests/vectors/), read by the node tests.
import { readFileSync } from "node:fs";
import { fileURLToPath } from "node:url";

export const VECTORS_DIR = fileURLToPath(new URL("../../tests/vectors/", import.meta.url));

/** A vectors file, parsed. */
export function vectors(name) {
  return JSON.parse(readFileSync(VECTORS_DIR + name, "utf8"));
}

/** Hex to bytes (throws on odd lengths or non-hex). */
export function fromHex(hex) {
  if (hex.length % 2 || /[^0-9a-f]/i.test(hex)) throw new Error(`not hex: ${hex.slice(0, 20)}`);
  const out = new Uint8Array(hex.length / 2);
  for (let i = 0; i < out.length; i++) out[i] = parseInt(hex.slice(2 * i, 2 * i + 2), 16);
  return out;
}

export function toHex(bytes) {
  return Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
}
