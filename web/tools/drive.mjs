// Drives Debian's headless Chromium with playwright-core (nothing downloads a browser), for the
// Python tests and benchmarks: node web/tools/drive.mjs <url> [--chromium PATH]
//
// Reads one JSON request a line on stdin and answers one JSON line on stdout:
//   {"eval": "<expression>"}       -> {"ok": <its value, awaited>} or {"error": "..."}
//   {"offline": true | false}      -> {"ok": null}: the page's network cut or restored
//   {"screenshot": "<path.png>"}   -> {"ok": null}: the page as shown, written to that file
//   {"profile_ms": <ms>}           -> {"ok": [[self ms, function, url:line], ...]}: the page's main
//                                     thread sampled by the DevTools CPU profiler, top 25
//   {"close": true}                -> closes the browser and exits
// The page's console goes to stderr.
import { createInterface } from "node:readline";

import { chromium } from "playwright-core";

const args = process.argv.slice(2);
const url = args[0];
const at = args.indexOf("--chromium");
const executablePath = at >= 0 ? args[at + 1] : "/usr/bin/chromium";

const browser = await chromium.launch({
  executablePath,
  args: [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-background-timer-throttling",
    "--disable-renderer-backgrounding",
    "--disable-backgrounding-occluded-windows",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
  ],
});
const context = await browser.newContext({ ignoreHTTPSErrors: true, viewport: { width: 1300, height: 800 } });
const page = await context.newPage();
page.on("console", (m) => process.stderr.write(`page ${m.type()}: ${m.text()}\n`));
page.on("pageerror", (e) => process.stderr.write(`page error: ${e.message}\n`));
await page.goto(url);
process.stdout.write(JSON.stringify({ ok: "loaded" }) + "\n");

/** Self time by function over `ms` of the page's main thread (DevTools Profiler). */
async function profile(ms) {
  const cdp = await page.context().newCDPSession(page);
  await cdp.send("Profiler.enable");
  await cdp.send("Profiler.setSamplingInterval", { interval: 500 });
  await cdp.send("Profiler.start");
  await new Promise((r) => setTimeout(r, ms));
  const { profile: p } = await cdp.send("Profiler.stop");
  const byNode = new Map(p.nodes.map((n) => [n.id, n]));
  const self = new Map();
  const dt = p.timeDeltas;
  p.samples.forEach((id, i) => {
    const f = byNode.get(id).callFrame;
    const key = `${f.functionName || "(anonymous)"}\t${f.url.split("/").pop()}:${f.lineNumber + 1}`;
    self.set(key, (self.get(key) ?? 0) + (dt[i] ?? 0) / 1000);
  });
  await cdp.detach();
  return [...self].sort((a, b) => b[1] - a[1]).slice(0, 25).map(([k, v]) => [Math.round(v), ...k.split("\t")]);
}

const lines = createInterface({ input: process.stdin });
for await (const line of lines) {
  let request;
  try {
    request = JSON.parse(line);
  } catch {
    process.stdout.write(JSON.stringify({ error: "not JSON" }) + "\n");
    continue;
  }
  if (request.close) break;
  try {
    let value = null;
    if ("offline" in request) await context.setOffline(Boolean(request.offline));
    else if (request.screenshot) await page.screenshot({ path: request.screenshot });
    else if (request.profile_ms) value = await profile(request.profile_ms);
    else value = await page.evaluate(request.eval);
    process.stdout.write(JSON.stringify({ ok: value ?? null }) + "\n");
  } catch (e) {
    process.stdout.write(JSON.stringify({ error: String(e.message ?? e) }) + "\n");
  }
}
setTimeout(() => process.exit(0), 5000).unref();
await browser.close();
process.exit(0);
