// The released envelope vectors (tests/vectors/sframe/) through the JavaScript receiver.
import assert from "node:assert/strict";
import { test } from "node:test";

import { deriveKey, parseBundle, RoomKeyring, SenderVerifier, SFrameError, toHex } from "../src/sframe.js";
import { fromHex, vectors } from "./vectors.js";

const doc = vectors("sframe/vectors.json");
const bundles = doc.bundles.map(parseBundle);

test("bundles parse and derive the released keys", async () => {
  const derived = new Map(doc.derived_keys.map((d) => [d.kid, d]));
  for (const bundle of bundles) {
    for (const s of bundle.senders) {
      const key = await deriveKey(s.baseKey, s.kid, bundle.suite);
      const d = derived.get(s.kid);
      assert.deepEqual([toHex(key.raw.encKey), toHex(key.raw.authKey), toHex(key.salt)], [d.enc_key, d.auth_key, d.salt]);
    }
  }
});

test("bad bundles are refused with what is wrong", () => {
  const good = doc.bundles[0];
  assert.throws(() => parseBundle({ ...good, suite: 9 }), /unknown cipher suite 9/);
  assert.throws(() => parseBundle({ ...good, epoch: -1 }), /epoch must be a non-negative integer/);
  const twice = { ...good, senders: [good.senders[0], { ...good.senders[1], kid: good.senders[0].kid }] };
  assert.throws(() => parseBundle(twice), /two senders share a KID or a speaker/);
  assert.throws(() => parseBundle({ ...good, senders: [{ ...good.senders[0], key: "00" }] }), /key must be 32-128 hex digits/);
  assert.throws(() => parseBundle({ ...good, room: "Bad Room" }), /room is not a valid name/);
});

for (const c of doc.streams) {
  test(`sealed stream ${c.name}`, async () => {
    const keyring = new RoomKeyring();
    await keyring.update(bundles[c.bundle]);
    for (const [i, step] of c.steps.entries()) {
      if ("bundle" in step) {
        await keyring.update(bundles[step.bundle]);
        continue;
      }
      const data = fromHex(step.data);
      if (step.error) {
        await assert.rejects(
          keyring.open(data, step.speaker, step.key_expr),
          (e) => e instanceof SFrameError && `${e.name}: ${e.message}` === step.error,
          `step ${i}: expected ${step.error}`,
        );
      } else {
        assert.equal(toHex(await keyring.open(data, step.speaker, step.key_expr)), step.plaintext, `step ${i}`);
      }
    }
  });
}

const profile = doc.signatures[0];
for (const c of profile.cases) {
  test(`signatures ${c.name}`, async () => {
    const sender = bundles[0].senders.find((s) => s.speaker === profile.speaker);
    assert.equal(toHex(sender.signingKey), profile.public_key);
    const verifier = new SenderVerifier(profile.key_expr);
    await verifier.setKids(new Map([[sender.kid, [sender.signingKey, sender.issuedAt]]]));
    const now = 100;
    const wall = sender.issuedAt + 10;
    const judged = [];
    for (const f of c.frames) judged.push(await verifier.admit(fromHex(f), now, wall));
    const asked = [];
    for (const s of c.signatures) asked.push((await verifier.takeSignature(fromHex(s), now, wall)).askHashes);
    assert.deepEqual(asked, c.asks_for_hashes);
    for (const h of c.hash_lists) await verifier.takeHashes(fromHex(h), now);
    assert.deepEqual(judged.map((j) => j.state), c.states);
    assert.equal(verifier.badSignatures, c.bad_signatures);
  });
}

test("a frame not signed in time is unsigned, and its speaker shown strictly", async () => {
  const sender = bundles[0].senders.find((s) => s.speaker === profile.speaker);
  const verifier = new SenderVerifier(profile.key_expr);
  await verifier.setKids(new Map([[sender.kid, [sender.signingKey, sender.issuedAt]]]));
  const judged = await verifier.admit(fromHex(profile.cases[0].frames[0]), 100, sender.issuedAt + 10);
  assert.deepEqual(verifier.expire(101), []);
  assert.deepEqual(verifier.expire(101.6), [judged]);
  assert.equal(judged.state, "unsigned");
  assert.ok(verifier.strict(105) && !verifier.strict(112));
});

test("a KID beyond 2^53 is refused with its exact value", async () => {
  const keyring = new RoomKeyring();
  await keyring.update(bundles[0]);
  const data = fromHex("f1a000007d00c8a842c0ea000032017c43e1655cfeb4cd90725e15007d0000dac459a0");
  await assert.rejects(keyring.open(data, "demo-a", "x"), /KID 11529215582952532034 is not a key of this room \(epoch 3\)/);
});
