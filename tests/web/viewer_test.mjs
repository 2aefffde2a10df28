// The browser half of ViewerBrowserTest (viewer_browser_test.cpp): opens the viewer in Debian's
// chromium, headless, through puppeteer-core, and prints one JSON object of what it saw for the
// C++ half to assert on. Argument: a JSON object {url, chromium, modules, classes:[{id, rgb}],
// candidates:[[x,y,z]...], screenshot}. Exit 0 with the JSON on stdout; 1 with a message.
import { createRequire } from 'node:module';
import { resolve } from 'node:path';
import { writeFileSync } from 'node:fs';

const args = JSON.parse(process.argv[2]);
// puppeteer-core lives in the build tree's node_modules, not beside this file.
const require = createRequire(resolve(args.modules) + '/');
const puppeteer = require('puppeteer-core');

const out = { consoleErrors: [], steps: [] };
const step = (s) => out.steps.push(s);

// Pixels of a PNG screenshot within `tol` of each colour, counted in the page itself (a canvas
// decodes the PNG; no image library needed here).
async function countColours(page, png, classes, tol) {
  return page.evaluate(async (b64, classes, tol) => {
    const img = new Image();
    img.src = 'data:image/png;base64,' + b64;
    await img.decode();
    const c = document.createElement('canvas');
    c.width = img.width;
    c.height = img.height;
    const g = c.getContext('2d');
    g.drawImage(img, 0, 0);
    const px = g.getImageData(0, 0, c.width, c.height).data;
    const counts = {};
    for (const k of classes) counts[k.id] = 0;
    for (let i = 0; i < px.length; i += 4) {
      for (const k of classes) {
        const r = (k.rgb >> 16) & 255, gr = (k.rgb >> 8) & 255, b = k.rgb & 255;
        if (Math.abs(px[i] - r) <= tol && Math.abs(px[i + 1] - gr) <= tol &&
            Math.abs(px[i + 2] - b) <= tol) {
          counts[k.id]++;
          break;
        }
      }
    }
    return counts;
  }, png, classes, tol);
}

async function waitIdle(page) {
  await page.waitForFunction(
      () => window.semmapViewer && window.semmapViewer.map && window.semmapViewer.idle(),
      { timeout: 20000, polling: 50 });
  // Two frames, so that what was built is on the canvas.
  await page.evaluate(() => new Promise((ok) => requestAnimationFrame(() =>
      requestAnimationFrame(ok))));
}

async function viewShot(page) {
  const view = await page.$('#view');
  return view.screenshot({ encoding: 'base64' });
}

const browser = await puppeteer.launch({
  executablePath: args.chromium,
  headless: true,
  args: ['--headless=new', '--no-sandbox', '--use-gl=swiftshader', '--enable-unsafe-swiftshader',
         '--window-size=1100,720'],
});
try {
  const page = await browser.newPage();
  await page.setViewport({ width: 1100, height: 720 });
  page.on('console', (m) => { if (m.type() === 'error') out.consoleErrors.push(m.text()); });
  page.on('pageerror', (e) => out.consoleErrors.push('page error: ' + e.message));
  page.on('requestfailed', (r) => out.consoleErrors.push('request failed: ' + r.url()));

  const t0 = Date.now();
  await page.goto(args.url, { waitUntil: 'load', timeout: 15000 });
  await waitIdle(page);
  out.loadedMs = Date.now() - t0;
  out.firstPictureMs = await page.evaluate(() => window.semmapViewer.firstPictureMs);
  out.map = await page.evaluate(() => window.semmapViewer.map);
  out.shown = await page.evaluate(() => window.semmapViewer.shown);
  out.viewerError = await page.evaluate(() => window.semmapViewer.error);
  step('loaded');

  // The overview: every class's colour counted, then the screenshot kept for the docs.
  const overview = await viewShot(page);
  out.before = await countColours(page, overview, args.classes, 6);
  if (args.screenshot) {
    writeFileSync(args.screenshot, Buffer.from(await page.screenshot({ encoding: 'base64' }),
                                               'base64'));
  }
  // The class with the most pixels hidden from the legend (a real click), counted again, shown.
  const top = Object.entries(out.before).sort((a, b) => b[1] - a[1])[0][0];
  out.toggled = Number(top);
  await page.click(`#legend li[data-class-id="${top}"]`);
  await waitIdle(page);
  out.after = await countColours(page, await viewShot(page), args.classes, 6);
  out.legendHidden = await page.$eval(`#legend li[data-class-id="${top}"]`,
                                      (li) => li.classList.contains('hidden'));
  await page.click(`#legend li[data-class-id="${top}"]`);
  await waitIdle(page);
  out.restored = await countColours(page, await viewShot(page), args.classes, 6);
  step('toggled');

  // A click on a known voxel: the view moves close above it; a candidate counts when a click at
  // its projected centre would hit it (nothing in front of it), then the mouse clicks there.
  for (const c of args.candidates) {
    await page.evaluate((c) => window.semmapViewer.lookAt(c, 12), c);
    await waitIdle(page);
    const p = await page.evaluate((c) => window.semmapViewer.project(c), c);
    const hit = await page.evaluate((p) => window.semmapViewer.pickAt(p.x, p.y), p);
    if (!hit || Math.hypot(hit.centre[0] - c[0], hit.centre[1] - c[1], hit.centre[2] - c[2]) >
                     1e-3) {
      continue;
    }
    await page.mouse.click(p.x, p.y);
    await page.waitForFunction(() => document.getElementById('voxel').dataset.label !== undefined,
                               { timeout: 10000, polling: 50 });
    out.clicked = c;
    out.clickedLabel = await page.$eval('#voxel', (el) => el.dataset.label);
    out.clickedPanel = await page.$eval('#voxel', (el) => el.textContent);
    out.clickedVoxel = await page.evaluate(() => window.semmapViewer.lastVoxel);
    break;
  }
  step('clicked');

  // The traversable surface around the clicked voxel, drawn.
  out.traversableCells = await page.evaluate(() => window.semmapViewer.showTraversable());
  step('traversable');
} finally {
  await browser.close();
}
process.stdout.write(JSON.stringify(out) + '\n');
