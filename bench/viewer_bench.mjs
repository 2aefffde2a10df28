// The viewer's speed on a large map (bench/run_viewer_bench): opens the page in headless chromium
// (software GL, as the browser test) and prints JSON: when the first picture came since the
// page's navigation, in SEMMAP_VIEWER_RUNS (default 5) new browsers (cold) and as many reloads
// of one (warm), with medians; when every chunk in view had its level of detail, voxels drawn,
// and frame intervals while orbiting the camera.
// Usage: node bench/viewer_bench.mjs URL NODE_MODULES_DIR [CHROMIUM]
import { createRequire } from 'node:module';
import { resolve } from 'node:path';

const [url, modules, chromium = '/usr/bin/chromium'] = process.argv.slice(2);
const puppeteer = createRequire(resolve(modules) + '/')('puppeteer-core');
const args = ['--headless=new', '--no-sandbox', '--use-gl=swiftshader', '--enable-unsafe-swiftshader',
              '--window-size=1280,800'];
const runs = Number(process.env.SEMMAP_VIEWER_RUNS || 5);
const median = (xs) => [...xs].sort((a, b) => a - b)[Math.floor(xs.length / 2)];

// Opens the page and waits for its first picture: since navigation, since the map was opened,
// and the breakdown (module start, listing).
async function firstPicture(page) {
  await page.goto(url, { waitUntil: 'load', timeout: 120000 });
  await page.waitForFunction(() => window.semmapViewer && window.semmapViewer.firstPictureMs !== null,
                             { timeout: 120000, polling: 10 });
  return page.evaluate(() => ({
    since_navigation_ms: window.semmapViewer.firstPictureSinceNavigationMs,
    since_open_ms: window.semmapViewer.firstPictureMs,
    timings: window.semmapViewer.timings,
    voxels: window.semmapViewer.shown,
  }));
}

const out = { runs };
// Cold: a new browser each time (a new profile, its GPU process, the bundle compiled for the
// first time).
const cold = [];
for (let i = 0; i < runs; ++i) {
  const browser = await puppeteer.launch({ executablePath: chromium, headless: true,
                                           protocolTimeout: 600000, args });
  try {
    const page = await browser.newPage();
    await page.setViewport({ width: 1280, height: 800 });
    cold.push(await firstPicture(page));
  } finally {
    await browser.close();
  }
}
out.cold_first_picture_since_navigation_ms = cold.map((r) => Math.round(r.since_navigation_ms));
out.cold_median_ms = median(out.cold_first_picture_since_navigation_ms);

const browser = await puppeteer.launch({ executablePath: chromium, headless: true,
                                         protocolTimeout: 600000, args });
try {
  const page = await browser.newPage();
  await page.setViewport({ width: 1280, height: 800 });
  const errors = [];
  page.on('pageerror', (e) => errors.push(e.message));
  // Warm: the same browser opening the page again (its cache holds the bundle: a 304).
  await firstPicture(page);
  const warm = [];
  for (let i = 0; i < runs; ++i) warm.push(await firstPicture(page));
  out.warm_first_picture_since_navigation_ms = warm.map((r) => Math.round(r.since_navigation_ms));
  out.warm_median_ms = median(out.warm_first_picture_since_navigation_ms);
  out.warm_since_open_ms = warm.map((r) => Math.round(r.since_open_ms));
  out.warm_module_start_ms = warm.map((r) => Math.round(r.timings.moduleStartMs));
  out.warm_renderer_ms = warm.map((r) => Math.round(r.timings.rendererMs));
  out.warm_opened_ms = warm.map((r) => Math.round(r.timings.openedMs));
  out.first_picture_voxels = warm[warm.length - 1].voxels;
  const t0 = Date.now();
  await page.waitForFunction(() => window.semmapViewer.idle(), { timeout: 120000, polling: 50 });
  out.lod_done_after_first_picture_ms = Date.now() - t0;
  out.voxels_drawn = await page.evaluate(() => window.semmapViewer.shown);
  // As a drag of the view draws them (a software renderer: at most 16,000 splats, half the
  // resolution), then the same turn drawn in full, as a still view is.
  const frames = await page.evaluate(() => window.semmapViewer.orbitFrames(7, 28));
  frames.sort((a, b) => a - b);
  out.orbit_frame_ms_median = frames[Math.floor(frames.length / 2)];
  out.orbit_frame_ms_max = frames[frames.length - 1];
  const still = await page.evaluate(() => window.semmapViewer.orbitFrames(7, 28, false));
  out.full_frame_ms_median = median(still);
  out.map = await page.evaluate(() => window.semmapViewer.map);
  out.errors = errors;
} finally {
  await browser.close();
}
console.log(JSON.stringify(out));
