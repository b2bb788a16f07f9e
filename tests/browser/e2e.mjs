// Browser end-to-end test of the demo (web/ served by `freespace serve`), in Debian's headless
// chromium driven by playwright-core:
//   1. writes a generated 640x480 scene + its label (cargo test ... write_browser_fixture);
//   2. starts the server on a free port (default models), waits for /readyz;
//   3. POSTs the fixture (photo, label, 16-bit sensor depth) to /segment directly (the
//      reference IoU); the sensor depth makes the test independent of installed models: with
//      none at all the server still returns depth and the page runs DASP on it;
//   4. uploads the same files in the page, waits for the overlay, checks that the IoU shown
//      equals the API's and that DASP ran in the browser (WASM), moves a post-processing
//      slider (WASM), checks an error message;
//   5. saves screenshots (desktop and phone-sized) to tests/browser/out/.
// Usage: node tests/browser/e2e.mjs   (env: FREESPACE_BIN, CHROMIUM, FREESPACE_MODELS — the
// server's models directory, as `scripts/test.sh --models DIR` exports it)
import { spawn, execFileSync } from "node:child_process";
import { mkdtempSync, readFileSync, mkdirSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";

const here = path.dirname(fileURLToPath(import.meta.url));
const repo = path.resolve(here, "../..");
const out = path.join(here, "out");
const fixtures = path.join(out, "fixtures");
const bin = process.env.FREESPACE_BIN || path.join(repo, "target/release/freespace");
const chromiumPath = process.env.CHROMIUM || "/usr/bin/chromium";
const deadline = setTimeout(() => { console.error("e2e: FAILED: timed out after 300 s"); cleanup(1); }, 300_000);

let server = null;
let context = null;
let profile = null;
function log(...a) { console.log("e2e:", ...a); }
async function cleanup(code) {
  try { if (context) await context.close(); } catch {}
  if (server && server.exitCode === null) server.kill("SIGTERM");
  if (profile) rmSync(profile, { recursive: true, force: true });
  clearTimeout(deadline);
  process.exit(code);
}
function check(cond, msg) { if (!cond) throw new Error(msg); }

async function main() {
  mkdirSync(fixtures, { recursive: true });
  log("writing the fixture scene");
  execFileSync("cargo", ["test", "--release", "-q", "-p", "freespace-cli", "--test", "http", "--", "--ignored", "--exact", "write_browser_fixture"], {
    cwd: repo, env: { ...process.env, FREESPACE_FIXTURE_DIR: fixtures }, stdio: ["ignore", "ignore", "inherit"],
  });
  const photoPath = path.join(fixtures, "room.png"), labelPath = path.join(fixtures, "room_label.png");
  const depthPath = path.join(fixtures, "room_depth.png");

  const models = process.env.FREESPACE_MODELS ? ["--models", process.env.FREESPACE_MODELS] : [];
  log(`models: ${process.env.FREESPACE_MODELS || "(the server's default, <repo>/models)"}`);
  server = spawn(bin, ["serve", "--addr", "127.0.0.1:0", "--workers", "1", ...models], { cwd: repo, stdio: ["ignore", "pipe", "inherit"], env: { ...process.env, RUST_LOG: "warn" } });
  const base = await new Promise((resolve, reject) => {
    let buf = "";
    server.stdout.on("data", (d) => {
      buf += d;
      const m = buf.match(/listening on (http:\/\/[0-9.:]+)/);
      if (m) resolve(m[1]);
    });
    server.on("exit", (c) => reject(new Error(`server exited (${c}) before listening`)));
  });
  for (let i = 0; ; i++) {
    const r = await fetch(`${base}/readyz`).catch(() => null);
    if (r && r.ok) { log("server ready:", JSON.stringify(await r.json())); break; }
    check(i < 600, "server not ready after 60 s");
    await new Promise((r) => setTimeout(r, 100));
  }

  const fd = new FormData();
  fd.append("image", new Blob([readFileSync(photoPath)], { type: "image/png" }), "room.png");
  fd.append("label", new Blob([readFileSync(labelPath)], { type: "image/png" }), "room_label.png");
  fd.append("depth", new Blob([readFileSync(depthPath)], { type: "image/png" }), "room_depth.png");
  fd.append("method", "auto");
  const api = await (await fetch(`${base}/segment`, { method: "POST", body: fd })).json();
  check(api.metrics && typeof api.metrics.iou === "number", `API answer without metrics: ${JSON.stringify(api).slice(0, 300)}`);
  log(`API: IoU ${api.metrics.iou} (${api.timings_ms.total_ms.toFixed(0)} ms, models ${api.models.join(", ")})`);

  profile = mkdtempSync(path.join(tmpdir(), "freespace-e2e-"));
  context = await chromium.launchPersistentContext(profile, {
    executablePath: chromiumPath,
    headless: true,
    args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-quic", "--no-first-run", "--disable-component-update", "--disable-sync"],
    viewport: { width: 1280, height: 900 },
  });
  const page = context.pages()[0] || (await context.newPage());
  const consoleErrors = [];
  page.on("console", (m) => { if (m.type() === "error") consoleErrors.push(m.text()); });
  page.on("pageerror", (e) => consoleErrors.push(String(e)));
  await page.goto(base + "/");
  await page.waitForFunction(() => document.getElementById("status").textContent.startsWith("Ready"), null, { timeout: 30_000 });
  log("page loaded, WASM ready");

  await page.setInputFiles("#photo", photoPath);
  await page.setInputFiles("#label", labelPath);
  await page.setInputFiles("#depth", depthPath);
  await page.click("#run");
  await page.waitForSelector('.card[data-ready="1"]', { timeout: 120_000 });
  const shown = await page.$eval(".iou-api", (e) => ({ text: e.textContent, full: e.dataset.iou }));
  log(`page: IoU shown ${shown.text} (data-iou ${shown.full})`);
  check(Number(shown.full) === api.metrics.iou, `page IoU ${shown.full} != API IoU ${api.metrics.iou}`);
  check(shown.text === api.metrics.iou.toFixed(4), `shown '${shown.text}' != ${api.metrics.iou.toFixed(4)}`);
  const dasp = await page.$eval(".dasp-cap", (e) => e.textContent);
  check(/DASP: \d+ superpixels/.test(dasp), `no DASP superpixels computed in the browser: '${dasp}'`);
  const overlay = await page.$eval("canvas.overlay", (c) => [c.width, c.height]);
  check(overlay[0] === 640 && overlay[1] === 480, `overlay is ${overlay}`);
  const post0 = await page.$eval(".iou-post", (e) => Number(e.dataset.iou));
  await page.$eval("#close_r", (e) => { e.value = "6"; e.dispatchEvent(new Event("input")); });
  const post1 = await page.$eval(".iou-post", (e) => Number(e.dataset.iou));
  log(`WASM post-processing: IoU ${post0.toFixed(4)} → ${post1.toFixed(4)} with closing radius 6`);
  check(Number.isFinite(post1), "no IoU after post-processing");
  log(dasp);
  await page.screenshot({ path: path.join(out, "e2e.png"), fullPage: true });

  // An upload that is not an image: the page shows the server's message.
  await page.setInputFiles("#photo", { name: "notes.png", mimeType: "image/png", buffer: Buffer.from("not an image at all") });
  await page.setInputFiles("#label", []);
  await page.setInputFiles("#depth", []);
  await page.click("#run");
  await page.waitForSelector("#error:not([hidden])", { timeout: 30_000 });
  const err = await page.$eval("#error", (e) => e.textContent);
  log(`error shown: ${err}`);
  check(/415 unsupported_format/.test(err), `unexpected error text: ${err}`);

  await page.setViewportSize({ width: 390, height: 844 });
  await page.screenshot({ path: path.join(out, "e2e-phone.png"), fullPage: false });
  const overflow = await page.evaluate(() => document.documentElement.scrollWidth - window.innerWidth);
  check(overflow <= 1, `page is ${overflow}px wider than a phone screen`);
  const bad = consoleErrors.filter((t) => !/Failed to load resource.*(415|4\d\d)/.test(t));
  check(bad.length === 0, `console errors: ${bad.join(" | ")}`);
  log(`screenshots: ${path.join(out, "e2e.png")}, ${path.join(out, "e2e-phone.png")}`);

  server.kill("SIGTERM");
  const code = await new Promise((r) => server.on("exit", r));
  check(code === 0, `server exit code ${code} after SIGTERM`);
  log("PASSED");
}

main().then(() => cleanup(0), (e) => { console.error("e2e: FAILED:", e.message || e); cleanup(1); });
