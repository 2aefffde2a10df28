// The browser half of ViewerBrowserTest (viewer_browser_test.cpp): opens the viewer in Debian's
// chromium, headless, through puppeteer-core, and prints one JSON object of what it saw for the
// C++ half to assert on. Argument: a JSON object {url, chromium, modules, classes:[{id, rgb}],
// candidates:[[x,y,z]...], screenshot, readyFile}; readyFile is written when the C++ half
// should ingest a far scan ({shift_m}). Exit 0 with the JSON on stdout; 1 with a message.
import { createRequire } from 'node:module';
import { resolve } from 'node:path';
import { writeFileSync } from 'node:fs';

const args = JSON.parse(process.argv[2]);
// puppeteer-core lives in the build tree's node_modules, not beside this file.
const require = createRequire(resolve(args.modules) + '/');
const puppeteer = require('puppeteer-core');

const out = { consoleErrors: [], steps: [] };
let closing = false;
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

// The bounds below are generous on purpose: on a cold machine (a first chromium start from disk,
// the other tests of the run beside it on two cores) a launch or the first page load can take
// tens of seconds; they only bound a hang, and the C++ half bounds the whole run.
async function waitIdle(page) {
  await page.waitForFunction(
      () => window.semmapViewer && window.semmapViewer.map && window.semmapViewer.idle(),
      { timeout: 60000, polling: 50 });
  // Two frames, so that what was built is on the canvas.
  await page.evaluate(() => new Promise((ok) => requestAnimationFrame(() =>
      requestAnimationFrame(ok))));
}

async function viewShot(page) {
  const view = await page.$('#view');
  return view.screenshot({ encoding: 'base64' });
}

// The view's class colours counted (countColours). Under load a headless screenshot of an idle
// page has come back without the drawn frame (every class 0 but a few pixels, once in a full
// test run beside the other tests): such a shot is taken again, two frames later, at most 4
// more times, and the retakes are reported (out.retakes). A view that never shows the colours
// still fails the C++ half's checks.
async function classCounts(page) {
  for (let shot = 0; ; ++shot) {
    const counts = await countColours(page, await viewShot(page), args.classes, 6);
    if (Object.values(counts).reduce((a, b) => a + b, 0) >= 1000 || shot === 4) return counts;
    out.retakes = (out.retakes || 0) + 1;
    await page.evaluate(() => new Promise((ok) => requestAnimationFrame(() =>
        requestAnimationFrame(ok))));
  }
}

const browser = await puppeteer.launch({
  executablePath: args.chromium,
  headless: true,
  timeout: 90000,
  // --disable-dev-shm-usage: a container's /dev/shm is often 64 MiB, too small for the GPU
  // process's shared buffers; chromium then uses files under /tmp instead.
  args: ['--headless=new', '--no-sandbox', '--use-gl=swiftshader', '--enable-unsafe-swiftshader',
         '--disable-dev-shm-usage', '--window-size=1100,720'],
  protocolTimeout: 120000,
});
try {
  const page = await browser.newPage();
  await page.setViewport({ width: 1100, height: 720 });
  // Errors until the test is done: closing the browser aborts the page's long poll of the change
  // feed, and that request's failure (reported or not, depending on timing) is no error of it.
  const error = (text) => { if (!closing) out.consoleErrors.push(text); };
  page.on('console', (m) => { if (m.type() === 'error') error(m.text()); });
  page.on('pageerror', (e) => error('page error: ' + e.message));
  page.on('requestfailed', (r) => error('request failed: ' + r.url()));
  // Every voxel page asked for, in order, and how the bundle came (its compression and caching).
  const voxelRequests = [];
  page.on('request', (r) => { if (r.url().includes('/voxels?')) voxelRequests.push(r.url()); });
  page.on('response', (r) => {
    if (new URL(r.url()).pathname !== '/viewer.js' || out.bundle) return;
    const h = r.headers();
    out.bundle = { status: r.status(), contentEncoding: h['content-encoding'] || '',
                   etag: h['etag'] || '', cacheControl: h['cache-control'] || '' };
  });

  const t0 = Date.now();
  await page.goto(args.url, { waitUntil: 'load', timeout: 60000 });
  await waitIdle(page);
  out.loadedMs = Date.now() - t0;
  out.firstPictureMs = await page.evaluate(() => window.semmapViewer.firstPictureMs);
  out.map = await page.evaluate(() => window.semmapViewer.map);
  out.shown = await page.evaluate(() => window.semmapViewer.shown);
  out.viewerError = await page.evaluate(() => window.semmapViewer.error);
  // The first coarse page was asked for once: by the page's inline script, while the bundle
  // came, and taken from there by viewer.js.
  out.firstVoxelRequest = voxelRequests[0];
  out.firstVoxelRequestCount = voxelRequests.filter((u) => u === voxelRequests[0]).length;
  step('loaded');

  // The overview: every class's colour counted, then the screenshot kept for the docs.
  out.before = await classCounts(page);
  if (args.screenshot) {
    writeFileSync(args.screenshot, Buffer.from(await page.screenshot({ encoding: 'base64' }),
                                               'base64'));
  }
  // The class with the most pixels hidden from the legend (a real click), counted again, shown.
  const top = Object.entries(out.before).sort((a, b) => b[1] - a[1])[0][0];
  out.toggled = Number(top);
  await page.click(`#legend li[data-class-id="${top}"]`);
  await waitIdle(page);
  out.after = await classCounts(page);
  out.legendHidden = await page.$eval(`#legend li[data-class-id="${top}"]`,
                                      (li) => li.classList.contains('hidden'));
  await page.click(`#legend li[data-class-id="${top}"]`);
  await waitIdle(page);
  out.restored = await classCounts(page);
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
                               { timeout: 30000, polling: 50 });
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

  // A scan far from everything drawn: the C++ half ingests it once told how far (whole tiles
  // of the map past its extent, from the feed's boxes), and only the voxel pages of the boxes
  // it changed are read again.
  const base = new URL(args.url).origin;
  const feed = await (await fetch(`${base}/api/v1/maps/street/changes?after_seq=0&timeout_s=0`))
      .json();
  const b0 = feed.events[0].boxes[0];
  const edge = b0[3] - b0[0];
  const listing = await (await fetch(`${base}/api/v1/maps`)).json();
  const ext = listing.maps.find((m) => m.name === 'street').extent;
  const shift = Math.ceil((ext.max[0] - ext.min[0] + 100) / edge) * edge;
  out.tileEdgeM = edge;
  out.shiftM = shift;
  out.extentBefore = ext;
  const seqBefore = await page.evaluate(() => window.semmapViewer.seq);
  const requestsBefore = voxelRequests.length;
  writeFileSync(args.readyFile, JSON.stringify({ shift_m: shift }));
  await page.waitForFunction((seq) => window.semmapViewer.seq > seq &&
                                 window.semmapViewer.refreshes.length > 0 &&
                                 window.semmapViewer.idle(),
                             { timeout: 60000, polling: 50 }, seqBefore);
  out.seqAfter = await page.evaluate(() => window.semmapViewer.seq);
  out.refreshes = await page.evaluate(() => window.semmapViewer.refreshes);
  out.voxelRequestsBefore = requestsBefore;
  out.voxelRequestsAfter = voxelRequests.slice(requestsBefore).map((u) => {
    const q = new URL(u).searchParams;
    return { min: q.get('min').split(',').map(Number), max: q.get('max').split(',').map(Number),
             depth: Number(q.get('depth')) };
  });
  out.consoleErrorsAfterIngest = out.consoleErrors.length;
  step('refreshed');
} finally {
  closing = true;
  await browser.close();
}
process.stdout.write(JSON.stringify(out) + '\n');
