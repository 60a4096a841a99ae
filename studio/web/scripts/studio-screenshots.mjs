// The README's studio pictures, taken from a running studio in Debian's Chromium (software GL,
// 1400 x 860, as the browser test sees it):
//   node studio/web/scripts/studio-screenshots.mjs http://127.0.0.1:8765/ CROWD OUT_DIR [MEASURE]
// writes OUT_DIR/studio.png (the crowd browser, the first member compared with the second),
// studio-overview.png (MEASURE, default n-gn, across the crowd) and studio-gallery.png.
import { join } from "node:path";
import { chromium } from "playwright-core";

const [url, crowdName, out, measure = "n-gn"] = process.argv.slice(2);
if (!url || !crowdName || !out) {
  console.error("usage: studio-screenshots.mjs STUDIO_URL CROWD OUT_DIR [MEASURE]");
  process.exit(2);
}
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM ?? "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
});
try {
  const page = await browser.newPage({ viewport: { width: 1400, height: 860 } });
  await page.goto(url);
  await page.waitForFunction(() => window.__crowdface.ready, null, { timeout: 120_000 });
  if ((await page.inputValue("#crowd-select")) !== crowdName) {
    const version = await page.evaluate(() => window.__crowdface.meshVersion);
    await page.selectOption("#crowd-select", crowdName);
    await page.waitForFunction((v) => window.__crowdface.meshVersion > v, version);
  }
  await page.waitForLoadState("networkidle");
  const ids = await page.locator("#member-list li").evaluateAll((lis) => lis.map((li) => li.dataset.id));
  await page.selectOption("#compare-with", ids[1]);
  await page.waitForFunction(() => document.querySelectorAll("#compare-panel tbody tr").length > 0);
  await page.waitForLoadState("networkidle");
  await page.screenshot({ path: join(out, "studio.png") });
  await page.click('button[data-tab="overview"]');
  await page.waitForSelector("#overview-plot circle.dot");
  await page.selectOption("#overview-measure", measure);
  await page.waitForFunction((m) => document.querySelector("#overview-measure").value === m
    && document.querySelector("#status").textContent.includes("members,"), measure);
  await page.screenshot({ path: join(out, "studio-overview.png") });
  await page.click('button[data-tab="gallery"]');
  await page.waitForFunction(() => document.querySelector("#status").textContent.includes("gallery:"), null, { timeout: 300_000 });
  await page.screenshot({ path: join(out, "studio-gallery.png") });
} finally {
  await browser.close();
}
