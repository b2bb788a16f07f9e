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
// Every wait is a named step with its own deadline, generous enough for a busy machine (load
// average 10 on 2 cores); one that runs out fails the test with its name, the server's last log
// lines and the browser's (console, page errors, failed requests).
// Usage: node tests/browser/e2e.mjs   (env: FREESPACE_BIN, CHROMIUM, FREESPACE_MODELS — the
// server's models directory, as `scripts/test.sh --models DIR` exports it)
import { spawn } from "node:child_process";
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

let server = null;
let context = null;
let profile = null;
function log(...a) { console.log("e2e:", ...a); }
async function cleanup(code) {
  try { if (context) await Promise.race([context.close(), sleep(30_000)]); } catch {}
  if (server && server.exitCode === null) server.kill("SIGTERM");
  if (profile) rmSync(profile, { recursive: true, force: true });
  process.exit(code);
}
function check(cond, msg) { if (!cond) throw new Error(msg); }

// The last lines of the server's output and of the browser's logs, printed when a step fails.
const KEEP = 40;
const serverLog = [];
const browserLog = [];
function remember(buf, line) { buf.push(line); if (buf.length > KEEP) buf.shift(); }
function lines(stream, onLine) {
  let rest = "";
  stream.on("data", (d) => {
    rest += d;
    const parts = rest.split("\n");
    rest = parts.pop();
    for (const l of parts) onLine(l);
  });
}
function dump() {
  console.error(`e2e: last ${serverLog.length} server log lines:`);
  for (const l of serverLog) console.error("  server| " + l);
  console.error(`e2e: last ${browserLog.length} browser log lines:`);
  for (const l of browserLog) console.error("  browser| " + l);
}

// Runs `fn` as the named step `name`; fails with the name if it takes longer than `seconds`.
class StepTimeout extends Error {}
async function step(name, seconds, fn) {
  let timer;
  const t0 = Date.now();
  const timeout = new Promise((_, reject) => {
    timer = setTimeout(() => reject(new StepTimeout(`timed out after ${seconds} s waiting for: ${name}`)), seconds * 1000);
  });
  try {
    return await Promise.race([fn(), timeout]);
  } catch (e) {
    if (e instanceof StepTimeout) throw e;
    throw new Error(`${name}: ${e.message || e}`);
  } finally {
    clearTimeout(timer);
    const s = (Date.now() - t0) / 1000;
    if (s > 5) log(`(${name}: ${s.toFixed(1)} s)`);
  }
}
const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

// A child process as a promise of its exit code, its stderr lines kept for the failure report.
function run(cmd, args, opts) {
  return new Promise((resolve, reject) => {
    const p = spawn(cmd, args, { ...opts, stdio: ["ignore", "ignore", "pipe"] });
    lines(p.stderr, (l) => { remember(serverLog, `${cmd}: ${l}`); process.stderr.write(l + "\n"); });
    p.on("error", reject);
    p.on("exit", (code) => (code === 0 ? resolve() : reject(new Error(`${cmd} exited with ${code}`))));
  });
}

async function main() {
  mkdirSync(fixtures, { recursive: true });
  log("writing the fixture scene");
  // --workspace: the features `cargo test --workspace` (scripts/test.sh) built with, so the test
  // binary is reused; `-p freespace-cli` alone resolves other features and rebuilds the workspace.
  await step("the fixture scene (cargo test write_browser_fixture)", 3600, () =>
    run("cargo", ["test", "--release", "--workspace", "--test", "http", "--", "--ignored", "--exact", "write_browser_fixture"], {
      cwd: repo, env: { ...process.env, FREESPACE_FIXTURE_DIR: fixtures },
    }));
  const photoPath = path.join(fixtures, "room.png"), labelPath = path.join(fixtures, "room_label.png");
  const depthPath = path.join(fixtures, "room_depth.png");

  const models = process.env.FREESPACE_MODELS ? ["--models", process.env.FREESPACE_MODELS] : [];
  log(`models: ${process.env.FREESPACE_MODELS || "(the server's default, <repo>/models)"}`);
  server = spawn(bin, ["serve", "--addr", "127.0.0.1:0", "--workers", "1", ...models], {
    cwd: repo, stdio: ["ignore", "pipe", "pipe"], env: { RUST_LOG: "info", ...process.env, NO_COLOR: "1" },
  });
  const exited = new Promise((resolve) => server.on("exit", (code, signal) => resolve(code ?? signal)));
  lines(server.stderr, (l) => { remember(serverLog, l); if (/WARN|ERROR|warning/.test(l)) process.stderr.write(l + "\n"); });
  const base = await step("the server's 'listening on' line", 300, () => new Promise((resolve, reject) => {
    lines(server.stdout, (l) => {
      remember(serverLog, l);
      const m = l.match(/listening on (http:\/\/[0-9.:]+)/);
      if (m) resolve(m[1]);
    });
    exited.then((c) => reject(new Error(`server exited (${c}) before listening`)));
  }));
  await step("GET /readyz to answer 200", 900, async () => {
    for (;;) {
      const r = await fetch(`${base}/readyz`).catch(() => null);
      if (r && r.ok) { log("server ready:", JSON.stringify(await r.json())); return; }
      await sleep(100);
    }
  });

  const fd = new FormData();
  fd.append("image", new Blob([readFileSync(photoPath)], { type: "image/png" }), "room.png");
  fd.append("label", new Blob([readFileSync(labelPath)], { type: "image/png" }), "room_label.png");
  fd.append("depth", new Blob([readFileSync(depthPath)], { type: "image/png" }), "room_depth.png");
  fd.append("method", "auto");
  const api = await step("POST /segment (the reference answer)", 900, async () =>
    (await fetch(`${base}/segment`, { method: "POST", body: fd })).json());
  check(api.metrics && typeof api.metrics.iou === "number", `API answer without metrics: ${JSON.stringify(api).slice(0, 300)}`);
  log(`API: IoU ${api.metrics.iou} (${api.timings_ms.total_ms.toFixed(0)} ms, models ${api.models.join(", ")})`);

  profile = mkdtempSync(path.join(tmpdir(), "freespace-e2e-"));
  context = await step("chromium to start", 600, () => chromium.launchPersistentContext(profile, {
    executablePath: chromiumPath,
    headless: true,
    timeout: 0, // the step's deadline applies
    args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-quic", "--no-first-run", "--disable-component-update", "--disable-sync"],
    viewport: { width: 1280, height: 900 },
  }));
  // Playwright's own waits never run out before the steps' deadlines do.
  context.setDefaultTimeout(0);
  const page = context.pages()[0] || (await context.newPage());
  const consoleErrors = [];
  page.on("console", (m) => {
    remember(browserLog, `console.${m.type()}: ${m.text()}`);
    if (m.type() === "error") consoleErrors.push(m.text());
  });
  page.on("pageerror", (e) => { remember(browserLog, `page error: ${e}`); consoleErrors.push(String(e)); });
  page.on("requestfailed", (r) => remember(browserLog, `request failed: ${r.method()} ${r.url()}: ${r.failure()?.errorText}`));
  page.on("response", (r) => remember(browserLog, `${r.status()} ${r.request().method()} ${r.url()}`));
  await step("the page to load (GET /)", 600, () => page.goto(base + "/"));
  await step("the page's WASM to be ready (#status 'Ready')", 600, () =>
    page.waitForFunction(() => document.getElementById("status").textContent.startsWith("Ready"), null, { timeout: 0 }));
  log("page loaded, WASM ready");

  await step("the files to be set in the page's inputs", 300, async () => {
    await page.setInputFiles("#photo", photoPath);
    await page.setInputFiles("#label", labelPath);
    await page.setInputFiles("#depth", depthPath);
    await page.click("#run");
  });
  await step("the page's overlay (.card[data-ready=1])", 900, () => page.waitForSelector('.card[data-ready="1"]', { timeout: 0 }));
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
  await step("the desktop screenshot", 300, () => page.screenshot({ path: path.join(out, "e2e.png"), fullPage: true }));

  // An upload that is not an image: the page shows the server's message.
  await step("the bad upload to be set in the page's inputs", 300, async () => {
    await page.setInputFiles("#photo", { name: "notes.png", mimeType: "image/png", buffer: Buffer.from("not an image at all") });
    await page.setInputFiles("#label", []);
    await page.setInputFiles("#depth", []);
    await page.click("#run");
  });
  await step("the page's error message (#error shown)", 600, () => page.waitForSelector("#error:not([hidden])", { timeout: 0 }));
  const err = await page.$eval("#error", (e) => e.textContent);
  log(`error shown: ${err}`);
  check(/415 unsupported_format/.test(err), `unexpected error text: ${err}`);

  await page.setViewportSize({ width: 390, height: 844 });
  await step("the phone screenshot", 300, () => page.screenshot({ path: path.join(out, "e2e-phone.png"), fullPage: false }));
  const overflow = await page.evaluate(() => document.documentElement.scrollWidth - window.innerWidth);
  check(overflow <= 1, `page is ${overflow}px wider than a phone screen`);
  const bad = consoleErrors.filter((t) => !/Failed to load resource.*(415|4\d\d)/.test(t));
  check(bad.length === 0, `console errors: ${bad.join(" | ")}`);
  log(`screenshots: ${path.join(out, "e2e.png")}, ${path.join(out, "e2e-phone.png")}`);

  server.kill("SIGTERM");
  const code = await step("the server to exit after SIGTERM", 300, () => exited);
  check(code === 0, `server exit code ${code} after SIGTERM`);
  log("PASSED");
}

main().then(() => cleanup(0), (e) => { console.error("e2e: FAILED:", e.message || e); dump(); cleanup(1); });
