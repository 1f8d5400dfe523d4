// The editor on a large mesh: frames per second while orbiting and the cost of brush feedback
// per pointer move, in headless Chromium (SwiftShader: CPU rendering, a lower bound for a
// browser with a GPU).  usage: node bench/editor_bench.mjs URL
import { chromium } from 'playwright-core';

const browser = await chromium.launch({ executablePath: '/usr/bin/chromium',
  args: ['--headless', '--no-sandbox', '--disable-gpu', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
         '--disable-background-networking', '--disable-component-update', '--no-first-run'] });
const page = await browser.newPage({ viewport: { width: 1280, height: 720 } });
await page.goto(process.argv[2]);
await page.waitForFunction(() => window.meshfim && window.meshfim.ready, null, { timeout: 120000 });
const box = await (await page.$('#left canvas')).boundingBox();
const cx = box.x + box.width / 2, cy = box.y + box.height / 2;
for (const mode of ['2d', '3d']) {
  await page.selectOption('#mode', mode);
  await page.fill('#size', '2');
  await page.evaluate(() => { window.meshfim.state.moveMs.length = 0; });
  for (let i = 0; i < 60; i++) await page.mouse.move(cx + 3 * Math.sin(i / 5) * 20, cy + 3 * Math.cos(i / 5) * 20);
  const ms = await page.evaluate(() => window.meshfim.state.moveMs.slice().sort((a, b) => a - b));
  console.log(`brush ${mode}: ${ms.length} moves, median ${ms[ms.length >> 1].toFixed(1)} ms, p90 ${ms[Math.floor(ms.length * 0.9)].toFixed(1)} ms`);
}
// orbit with the right button for 3 s and count frames
await page.mouse.move(cx, cy);
await page.mouse.down({ button: 'right' });
const f0 = await page.evaluate(() => window.meshfim.state.frames), t0 = Date.now();
for (let i = 0; Date.now() - t0 < 3000; i++) await page.mouse.move(cx + 200 * Math.sin(i / 20), cy + 50 * Math.cos(i / 20));
const f1 = await page.evaluate(() => window.meshfim.state.frames);
await page.mouse.up({ button: 'right' });
console.log(`orbit: ${((f1 - f0) / ((Date.now() - t0) / 1000)).toFixed(1)} frames/s`);
await browser.close();
