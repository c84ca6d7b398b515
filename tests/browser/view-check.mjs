// Opens the live view in headless Chromium and reports, from the page itself,
// how many agents it draws and how the step counter moves.
// Usage: node view-check.mjs URL SCREENSHOT.png  (CHROMIUM: the browser, default /usr/bin/chromium;
// VIEW_EPOCHS=N: report once the page knows N epochs, a live change's included, and has drawn a frame of the last)
import { chromium } from "playwright-core";

const [url, screenshot] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-gpu", "--disable-background-networking"],
});
try {
  const page = await browser.newPage({ viewport: { width: 1060, height: 600 } });
  await page.goto(url);
  await page.waitForFunction(() => window.formationView && window.formationView.step >= 0, null, { timeout: 30000 });
  const first = await page.evaluate(() => ({ ...window.formationView }));
  await page.waitForFunction((s) => window.formationView.step > s + 10, first.step, { timeout: 30000 });
  const epochs = Number(process.env.VIEW_EPOCHS || 0);
  if (epochs > 0) {
    await page.waitForFunction((n) => window.formationView.epochs >= n, epochs, { timeout: 60000 });
    const known = await page.evaluate(() => window.formationView.step);
    await page.waitForFunction((s) => window.formationView.step > s + 10, known, { timeout: 30000 });
  }
  await page.waitForTimeout(500);
  const later = await page.evaluate(() => ({ ...window.formationView }));
  const header = await page.textContent("header");
  if (screenshot) await page.screenshot({ path: screenshot });
  console.log(JSON.stringify({ first, later, header }));
} finally {
  await browser.close();
}
