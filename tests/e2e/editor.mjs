// Drives `meshfim edit` in real headless Chromium with real mouse events; prints JSON results.
// usage: node tests/e2e/editor.mjs URL SCREENSHOT_DIR
import { chromium } from 'playwright-core';

const [url, outDir] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
  args: ['--headless', '--no-sandbox', '--disable-gpu', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
         '--disable-quic', '--no-first-run', '--disable-background-networking', '--disable-component-update', '--disable-sync'],
});
const page = await browser.newPage({ viewport: { width: 1280, height: 720 } });
const errors = [];
page.on('pageerror', (e) => errors.push(String(e)));
await page.goto(url);
await page.waitForFunction(() => window.meshfim && window.meshfim.ready, null, { timeout: 60000 });
const out = { errors };
const box = await (await page.$('#left canvas')).boundingBox();
const pick = (x, y) => page.evaluate(([x, y]) => window.meshfim.pickAt(x, y), [x, y]);
const last = () => page.evaluate(() => window.meshfim.state.lastStroke);
async function stroke(points, shift = false) {
  const before = await page.evaluate(() => JSON.stringify(window.meshfim.state.lastStroke));
  if (shift) await page.keyboard.down('Shift');
  await page.mouse.move(points[0][0], points[0][1]);
  await page.mouse.down();
  for (const [x, y] of points.slice(1)) await page.mouse.move(x, y, { steps: 3 });
  await page.mouse.up();
  if (shift) await page.keyboard.up('Shift');
  await page.waitForFunction((b) => JSON.stringify(window.meshfim.state.lastStroke) !== b, before, { timeout: 20000 });
  return last();
}
// a point on the mesh near the canvas center
let cx = box.x + box.width / 2, cy = box.y + box.height / 2, hit = await pick(cx, cy);
for (let d = 10; !hit && d < 200; d += 10) { cy += 10; hit = await pick(cx, cy); }
// 1. a 2D stroke (rings 1), dragged over a few pixels
await page.selectOption('#mode', '2d');
await page.fill('#size', '1');
out.stroke2d = await stroke([[cx, cy], [cx + 2, cy + 1], [cx + 4, cy + 2]]);
// 2. a 3D stroke next to it (sphere), added to the selection
await page.selectOption('#mode', '3d');
await page.fill('#size', '2');
out.stroke3d = await stroke([[cx + 6, cy], [cx + 8, cy + 1]]);
// 3. an orphan stroke: the farthest pixel from the selection that hits the mesh
await page.selectOption('#mode', '2d');
await page.fill('#size', '0');
let far = null;
for (const [fx, fy] of [[0.1, 0.1], [0.9, 0.9], [0.1, 0.9], [0.9, 0.1], [0.2, 0.5], [0.8, 0.5], [0.5, 0.15], [0.5, 0.85]]) {
  const x = box.x + fx * box.width, y = box.y + fy * box.height, h = await pick(x, y);
  if (h) { far = [x, y]; break; }
}
out.orphan = far ? await stroke([far]) : null;
// 4. the context ring for width 1 and 3
for (const w of [1, 3]) {
  await page.fill('#width', String(w));
  await page.dispatchEvent('#width', 'change');
  await page.waitForFunction((w) => fetch('/api/state').then((r) => r.json()).then((s) => s.width === w), w);
  out['context' + w] = await page.evaluate(() => fetch('/api/state').then((r) => r.json()));
}
// 5. regenerate, accept, undo, redo, save
const waitStatus = (re) => page.waitForFunction((re) => new RegExp(re).test(document.getElementById('status').textContent), re, { timeout: 120000 });
out.selectionBeforeRegenerate = (await page.evaluate(() => fetch('/api/state').then((r) => r.json()))).selection;
await page.click('#regenerate');
await waitStatus('^(patch|error)');
out.regenerate = await page.textContent('#status');
await page.screenshot({ path: outDir + '/editor-patch.png' });
const shown = () => page.evaluate(() => window.meshfim.shown());
out.status = {};
await page.click('#accept'); await waitStatus('^(accepted|error)');
out.status.accept = await page.textContent('#status');
out.accept = await page.evaluate(() => fetch('/api/state').then((r) => r.json()));
out.shownAccepted = await shown();
await page.click('#undo'); await waitStatus('^(undone|error)');
out.status.undo = await page.textContent('#status');
out.undo = await page.evaluate(() => fetch('/api/state').then((r) => r.json()));
out.shownUndone = await shown();
await page.click('#redo'); await waitStatus('^(redone|error)');
out.status.redo = await page.textContent('#status');
out.shownRedone = await shown();
await page.click('#save'); await waitStatus('^(saved|error)');
out.save = await page.textContent('#status');
await page.screenshot({ path: outDir + '/editor.png' });
console.log(JSON.stringify(out));
await browser.close();
