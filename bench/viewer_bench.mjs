// The viewer's speed on a large map (bench/run_viewer_bench): opens the page in headless chromium
// (software GL, as the browser test) and prints JSON: when the first picture came (since the
// page's navigation and since the map was opened), when every chunk in view had its level of
// detail, voxels drawn, and frame intervals while orbiting the camera.
// Usage: node bench/viewer_bench.mjs URL NODE_MODULES_DIR [CHROMIUM]
import { createRequire } from 'node:module';
import { resolve } from 'node:path';

const [url, modules, chromium = '/usr/bin/chromium'] = process.argv.slice(2);
const puppeteer = createRequire(resolve(modules) + '/')('puppeteer-core');
const browser = await puppeteer.launch({
  executablePath: chromium,
  headless: true,
  protocolTimeout: 600000,
  args: ['--headless=new', '--no-sandbox', '--use-gl=swiftshader', '--enable-unsafe-swiftshader',
         '--window-size=1280,800'],
});
const out = {};
try {
  const page = await browser.newPage();
  await page.setViewport({ width: 1280, height: 800 });
  const errors = [];
  page.on('pageerror', (e) => errors.push(e.message));
  // A cold start first (a new browser profile, its GPU process, three's module compiled for the
  // first time), then the measured load in the warm browser, as a user who opens a second map.
  await page.goto(url, { waitUntil: 'load', timeout: 120000 });
  await page.waitForFunction(() => window.semmapViewer && window.semmapViewer.firstPictureMs !== null,
                             { timeout: 120000, polling: 10 });
  out.cold_first_picture_since_navigation_ms =
      await page.evaluate(() => window.semmapViewer.firstPictureSinceNavigationMs);
  const t0 = Date.now();
  await page.goto(url, { waitUntil: 'load', timeout: 60000 });
  await page.waitForFunction(() => window.semmapViewer && window.semmapViewer.firstPictureMs !== null,
                             { timeout: 60000, polling: 10 });
  out.first_picture_since_navigation_ms =
      await page.evaluate(() => window.semmapViewer.firstPictureSinceNavigationMs);
  out.first_picture_since_open_ms = await page.evaluate(() => window.semmapViewer.firstPictureMs);
  out.timings_since_navigation_ms = await page.evaluate(() => window.semmapViewer.timings);
  out.first_picture_voxels = await page.evaluate(() => window.semmapViewer.shown);
  await page.waitForFunction(() => window.semmapViewer.idle(), { timeout: 120000, polling: 50 });
  out.lod_done_ms = Date.now() - t0;
  out.voxels_drawn = await page.evaluate(() => window.semmapViewer.shown);
  const frames = await page.evaluate(() => window.semmapViewer.orbitFrames(5, 20));
  frames.sort((a, b) => a - b);
  out.orbit_frame_ms_median = frames[Math.floor(frames.length / 2)];
  out.orbit_frame_ms_max = frames[frames.length - 1];
  // Close in: the chunks near the camera at full depth.
  const ext = await page.evaluate(() => window.semmapViewer.map);
  out.map = ext;
  out.errors = errors;
} finally {
  await browser.close();
}
console.log(JSON.stringify(out));
