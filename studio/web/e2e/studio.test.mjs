// End-to-end test of the studio in Debian's Chromium, driven by playwright-core (no browser download).
// Starts the real Python studio on a free port over a temporary folder, and restarts it once.
import { test } from "node:test";
import assert from "node:assert/strict";
import { execFileSync, spawn } from "node:child_process";
import { existsSync, mkdtempSync, mkdirSync, readFileSync } from "node:fs";
import { createServer } from "node:net";
import { tmpdir } from "node:os";
import { join, resolve } from "node:path";
import { chromium } from "playwright-core";

const repo = resolve(import.meta.dirname, "../../..");
const python = process.env.CROWDFACE_PYTHON ?? join(repo, ".venv/bin/python");
const browserPath = process.env.CHROMIUM ?? "/usr/bin/chromium";
const artifacts = join(repo, "test-artifacts");
mkdirSync(artifacts, { recursive: true });

function freePort() {
  return new Promise((ok) => {
    const s = createServer();
    s.listen(0, "127.0.0.1", () => { const { port } = s.address(); s.close(() => ok(port)); });
  });
}

async function startStudio(root, port) {
  const proc = spawn(python, ["-m", "crowdface.cli", "studio", root, "--port", String(port)], { stdio: ["ignore", "pipe", "pipe"] });
  let log = "";
  proc.stdout.on("data", (d) => { log += d; });
  proc.stderr.on("data", (d) => { log += d; });
  for (let i = 0; i < 200; i++) {
    try {
      const r = await fetch(`http://127.0.0.1:${port}/api/state`);
      if (r.ok) return { proc, log: () => log };
    } catch { /* not up yet */ }
    await new Promise((r) => setTimeout(r, 100));
  }
  proc.kill();
  throw new Error(`studio did not start:\n${log}`);
}

async function stop(studio) {
  studio.proc.kill("SIGTERM");
  await new Promise((r) => studio.proc.once("exit", r));
}

test("create a crowd, edit a member, export, restart and find the edit", { timeout: 240_000 }, async () => {
  const root = mkdtempSync(join(tmpdir(), "crowdface-studio-"));
  const port = await freePort();
  let studio = await startStudio(root, port);
  const browser = await chromium.launch({
    executablePath: browserPath,
    args: ["--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
      "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"],
  });
  try {
    const page = await browser.newPage({ viewport: { width: 1400, height: 860 } });
    page.on("pageerror", (e) => console.error("page error:", e));
    const consoleErrors = [];
    page.on("console", (m) => { if (m.type() === "error") consoleErrors.push(m.text()); });
    const url = `http://127.0.0.1:${port}/`;
    await page.goto(url);
    await page.waitForSelector("#mix-table input");

    // An empty studio: a download says there is nothing to download, instead of hanging.
    await page.click('button[data-tab="browser"]');
    await page.click("#download-member");
    await page.waitForFunction(() => document.querySelector("#status").className === "error"
      && document.querySelector("#status").textContent.includes("nothing to download"));
    await page.click("#download-crowd");
    await page.waitForFunction(() => document.querySelector("#status").className === "error"
      && document.querySelector("#status").textContent.includes("nothing to download"));
    await page.click('button[data-tab="new"]');

    // New crowd (Fig. E.1): every bad field is explained next to it, all at once, in the studio's words.
    await page.fill('input[name="name"]', "e2e");
    await page.fill('input[name="size"]', "2.5");
    const mixInputs = page.locator("#mix-table input[data-pop]");
    await mixInputs.nth(0).fill("60");
    await page.fill('input[name="asymmetry"]', "1.5");
    await page.fill('input[name="ages"]', "40-20");
    await page.click("#generate");
    await page.waitForFunction(() => document.querySelector('.error[data-field="mix"]').textContent.includes("not 100")
      && document.querySelector('.error[data-field="size"]').textContent.includes("whole number")
      && document.querySelector('.error[data-field="asymmetry"]').textContent.includes("from 0")
      && document.querySelector('.error[data-field="ages"]').textContent.includes("younger to an older"));
    assert.ok(!(await page.textContent("#tab-new")).includes("--"), "no command-line flags in the form's messages");
    await page.screenshot({ path: join(artifacts, "studio-new-crowd-error.png") });
    await page.fill('input[name="size"]', "6");
    await page.fill('input[name="asymmetry"]', "0.5");
    await mixInputs.nth(1).fill("40");
    assert.equal(await page.textContent("#mix-total"), "100");
    // Ages a population of the mix does not cover are refused, naming it and its ages.
    await page.fill('input[name="ages"]', "45-60");
    await page.click("#generate");
    await page.waitForFunction(() => /covers .* aged \d+-\d+ only/.test(document.querySelector('.error[data-field="ages"]').textContent));
    await page.fill('input[name="ages"]', "20-40");
    assert.equal(await page.textContent('.error[data-field="ages"]'), "", "a corrected field drops its error");
    await page.screenshot({ path: join(artifacts, "studio-new-crowd.png") });
    await page.click("#generate");
    await page.waitForFunction(() => window.__crowdface.ready && !document.querySelector("#tab-browser").hidden, null, { timeout: 120_000 });
    assert.equal(await page.locator("#member-list li").count(), 6);
    assert.equal(await page.inputValue('input[name="name"]'), "e2e-2", "the form offers a name not taken");
    const ages = (await page.locator("#member-list li").allTextContents()).map((t) => Number(/· (\d+) y ·/.exec(t)?.[1]));
    assert.ok(ages.every((a) => a >= 20 && a <= 40), `members aged 20-40, got ${ages}`);
    // The filter matches words: "male" finds the men only, not every "female" too.
    await page.fill("#member-filter", "male");
    const shown = await page.locator("#member-list li").allTextContents();
    assert.ok(shown.length > 0 && shown.every((t) => t.includes("· M ·")), `filter "male" shows ${shown}`);
    await page.fill("#member-filter", "");

    // Tab order: from the filter, Tab lands on the member list; the arrows open the next member.
    const firstId = await page.locator("#member-list li").first().getAttribute("data-id");
    const secondId = await page.locator("#member-list li").nth(1).getAttribute("data-id");
    await page.focus("#member-filter");
    await page.keyboard.press("Tab");
    assert.equal(await page.evaluate(() => document.activeElement.closest("#member-list li")?.dataset.id), firstId);
    await page.keyboard.press("ArrowDown");
    await page.waitForFunction((id) => document.querySelector("#member-list li.selected")?.dataset.id === id
      && document.querySelector("#status").textContent.startsWith(id), secondId);
    assert.equal(await page.evaluate(() => document.activeElement.dataset.id), secondId, "focus follows the open member");
    await page.keyboard.press("ArrowUp");
    await page.waitForFunction((id) => document.querySelector("#status").textContent.startsWith(id), firstId);

    // A value typed on one member, then another member opened before the save starts: the
    // value is saved on the first member, and the second keeps its own.
    const savedDoc = () => JSON.parse(readFileSync(join(root, "e2e", "crowd.json"), "utf8"));
    const enEn = (doc, id) => doc.members.find((m) => m.id === id).requested_mm[doc.measurement_set.ids.indexOf("en-en")];
    const beforeSwitch = savedDoc();
    const typedEnEn = (enEn(beforeSwitch, firstId) + 0.4).toFixed(1);
    await page.fill('.mrow[data-id="en-en"] input[type="number"]', typedEnEn);
    await page.press('.mrow[data-id="en-en"] input[type="number"]', "Enter");
    await page.click(`#member-list li[data-id="${secondId}"]`);
    await page.waitForFunction((id) => document.querySelector("#status").textContent.startsWith(id), secondId);
    const afterSwitch = savedDoc();
    assert.ok(Math.abs(enEn(afterSwitch, firstId) - Number(typedEnEn)) < 0.05, `${firstId} en-en ${enEn(afterSwitch, firstId)}, typed ${typedEnEn}`);
    assert.equal(enEn(afterSwitch, secondId), enEn(beforeSwitch, secondId), `${secondId} kept its own en-en`);
    await page.click(`#member-list li[data-id="${firstId}"]`);
    await page.waitForFunction((id) => document.querySelector("#status").textContent.startsWith(id), firstId);

    // Search across all measurements: only the rows that match stay.
    const allRows = await page.locator("#measure-panel .mrow").count();
    await page.fill("#measure-search", "nose");
    // Each row shown names the nose or stands in the Nose group.
    const noseRows = await page.locator("#measure-panel .mrow").evaluateAll((rows) => rows.map((r) => {
      let h = r.previousElementSibling;
      while (h && h.tagName !== "H3") h = h.previousElementSibling;
      return `${h?.textContent}: ${r.querySelector(".name").textContent}`;
    }));
    assert.ok(noseRows.length > 0 && noseRows.length < allRows, `search "nose": ${noseRows.length} of ${allRows} rows`);
    assert.ok(noseRows.every((t) => /^Nose:|nose|nasal/i.test(t)), `search "nose" shows ${noseRows}`);
    await page.fill("#measure-search", "ch-ch");
    assert.equal(await page.locator("#measure-panel .mrow").count(), 1);
    await page.fill("#measure-search", "zzz");
    assert.match(await page.textContent("#measure-panel"), /No measurement matches/);
    await page.fill("#measure-search", "");

    // Crowd browser (Fig. E.2): move a slider, the value shows and the mesh changes.
    const row = page.locator('.mrow[data-id="ch-ch"]');
    const before = Number(await row.locator('input[type="number"]').inputValue());
    const version = await page.evaluate(() => window.__crowdface.meshVersion);
    const sum = await page.evaluate(() => window.__crowdface.positionsSum);
    const slider = row.locator('input[type="range"]');
    await slider.focus();  // grabbing a slider fetches its blend shape
    await page.waitForFunction(() => window.__crowdface.blendShapes > 0);
    await page.evaluate(() => { window.__crowdface.measureLatency = true; window.__crowdface.inputMs.length = 0; window.__crowdface.frameMs.length = 0; });
    for (let i = 0; i < 25; i++) await page.keyboard.press("ArrowRight");
    await page.waitForFunction((v) => window.__crowdface.meshVersion > v && !Number.isNaN(window.__crowdface.lastUpdateMs), version);
    // The app's own work per input event and per redrawn frame (reported, not asserted: timings
    // on a loaded machine are not behaviour).
    const work = await page.evaluate(() => ({ input: window.__crowdface.inputMs, frame: window.__crowdface.frameMs }));
    const median = (a) => [...a].sort((x, y) => x - y)[Math.floor(a.length / 2)];
    assert.equal(work.input.length, 25, "every key press was an input event");
    assert.ok(work.frame.length >= 1 && work.frame.length <= 25, `${work.frame.length} frames for 25 inputs`);
    console.log(`slider input events: app's own work median ${median(work.input).toFixed(2)} ms, max ${Math.max(...work.input).toFixed(2)} ms; `
      + `${work.frame.length} blend-shape frames for 25 inputs, work median ${median(work.frame).toFixed(1)} ms, max ${Math.max(...work.frame).toFixed(1)} ms`);
    const shownValue = Number(await row.locator('input[type="number"]').inputValue());
    assert.ok(Math.abs(shownValue - (before + 2.5)) < 0.15, `slider shows ${shownValue}, expected ${before + 2.5}`);
    assert.notEqual(await page.evaluate(() => window.__crowdface.positionsSum), sum, "the mesh changed");
    const updateMs = await page.evaluate(() => window.__crowdface.lastUpdateMs);
    const renderMs = await page.evaluate(() => window.__crowdface.lastRenderMs);
    console.log(`slider input to redrawn mesh: ${updateMs.toFixed(1)} ms (of which the WebGL render call: ${renderMs.toFixed(1)} ms)`);
    await page.waitForFunction(() => document.querySelector("#status").textContent.startsWith("saved"));
    await page.check("#toggle-landmarks");
    // A landmark names itself under the pointer.
    const tip = await page.evaluate(() => window.__crowdface.landmarkPoint("prn"));
    await page.mouse.move(tip.x, tip.y);
    await page.waitForFunction(() => !document.querySelector(".landmark-tip").hidden);
    assert.match(await page.textContent(".landmark-tip"), /pronasale \(prn\)/);
    await page.screenshot({ path: join(artifacts, "studio-browser.png") });
    const memberId = await page.locator("#member-list li.selected").getAttribute("data-id");

    const doc = JSON.parse(readFileSync(join(root, "e2e", "crowd.json"), "utf8"));
    const saved = doc.members.find((m) => m.id === memberId).requested_mm[doc.measurement_set.ids.indexOf("ch-ch")];
    assert.ok(Math.abs(saved - shownValue) < 0.15, `crowd.json has ${saved}, the page showed ${shownValue}`);

    // Before and after: the sampled face while "before edits" is ticked, the edited one after.
    const editedSum = await page.evaluate(() => window.__crowdface.positionsSum);
    await page.check("#show-sampled");
    await page.waitForFunction((s) => window.__crowdface.positionsSum !== s && document.querySelector("#status").textContent.includes("as sampled"), editedSum);
    await page.uncheck("#show-sampled");
    await page.waitForFunction((s) => window.__crowdface.positionsSum === s, editedSum);

    // Compare two members side by side, their differing measures listed (largest in SD first).
    const other = await page.locator("#member-list li").nth(2).getAttribute("data-id");
    await page.selectOption("#compare-with", other);
    await page.waitForFunction(() => !document.querySelector("#compare-panel").hidden && document.querySelectorAll("#compare-panel tbody tr").length > 0);
    assert.match(await page.textContent("#compare-panel h3"), new RegExp(`${memberId} \\(left\\) and ${other} \\(right\\)`));
    const sds = await page.locator("#compare-panel tbody tr td:nth-child(4)").allTextContents();
    const sdOf = (t) => Math.abs(Number(/\(([-+\d.]+) SD\)/.exec(t)[1]));
    assert.ok(sds.every((t, k) => k === 0 || sdOf(sds[k - 1]) >= sdOf(t) - 0.05), `sorted by SD: ${sds.slice(0, 5)}`);
    await page.screenshot({ path: join(artifacts, "studio-compare.png") });
    await page.selectOption("#compare-with", "");
    await page.waitForFunction(() => document.querySelector("#compare-panel").hidden);

    // Downloads: the member as a GLB file, the whole crowd as a zip (with progress).
    await page.selectOption("#member-format", "glb");
    const [memberFile] = await Promise.all([page.waitForEvent("download"), page.click("#download-member")]);
    assert.equal(memberFile.suggestedFilename(), `e2e-${memberId}.glb`);
    const glb = readFileSync(await memberFile.path());
    assert.equal(glb.subarray(0, 4).toString("latin1"), "glTF", "a binary glTF");
    await page.waitForFunction(() => document.querySelector("#status").textContent.startsWith("downloaded"));
    await page.selectOption("#crowd-formats", "glb");
    const [crowdFile] = await Promise.all([page.waitForEvent("download", { timeout: 120_000 }), page.click("#download-crowd")]);
    assert.equal(crowdFile.suggestedFilename(), "e2e-glb.zip");
    const listing = execFileSync("unzip", ["-Z1", await crowdFile.path()], { encoding: "utf8" }).split("\n");
    for (const entry of ["e2e/crowd.json", "e2e/measurements.csv", "e2e/gallery.glb", `e2e/meshes/${memberId}.glb`]) {
      assert.ok(listing.includes(entry), `${entry} in the crowd's zip: ${listing.slice(0, 12)}`);
    }
    assert.ok(!existsSync(join(root, "e2e", "meshes")), "a download writes nothing into the crowd's folder");

    // The overview: one dot per member against its norm; a click on a dot opens that member.
    await page.click('button[data-tab="overview"]');
    await page.waitForSelector("#overview-plot circle.dot");
    await page.selectOption("#overview-measure", "n-gn");
    await page.waitForFunction(() => document.querySelector("#status").textContent.startsWith("Face height")
      || document.querySelector("#status").textContent.includes("members,"));
    assert.equal(await page.locator("#overview-plot circle.dot").count(), 6);
    await page.screenshot({ path: join(artifacts, "studio-overview.png") });
    const dotId = await page.locator("#overview-plot circle.dot").nth(3).getAttribute("data-id");
    await page.locator("#overview-plot circle.dot").nth(3).click();
    await page.waitForFunction((id) => !document.querySelector("#tab-browser").hidden
      && document.querySelector("#member-list li.selected")?.dataset.id === id, dotId);

    // Gallery: every member stands in it, and clicking a face opens that member.
    await page.click('button[data-tab="gallery"]');
    await page.waitForFunction(() => window.__crowdface.galleryMembers.length > 0, null, { timeout: 60_000 });
    const members = await page.locator("#member-list li").evaluateAll((lis) => lis.map((li) => li.dataset.id));
    assert.deepEqual([...(await page.evaluate(() => window.__crowdface.galleryMembers))].sort(), [...members].sort());
    await page.screenshot({ path: join(artifacts, "studio-gallery.png") });
    // Filtered by sex it shows only the women; a second visit with nothing changed parses nothing.
    const women = (await page.locator("#member-list li").allTextContents()).filter((t) => t.includes("· F ·")).map((t) => t.split(" ")[0]);
    await page.selectOption("#gallery-sex", "female");
    await page.waitForFunction((n) => window.__crowdface.galleryMembers.length === n, women.length);
    assert.deepEqual([...(await page.evaluate(() => window.__crowdface.galleryMembers))].sort(), women.sort());
    assert.match(await page.textContent("#gallery-count"), new RegExp(`^${women.length} of 6 members`));
    await page.selectOption("#gallery-sex", "");
    const loads = await page.evaluate(() => window.__crowdface.galleryLoads);
    await page.click('button[data-tab="browser"]');
    await page.click('button[data-tab="gallery"]');
    await page.waitForFunction(() => document.querySelector("#status").textContent.includes("gallery: 6 members"));
    assert.equal(await page.evaluate(() => window.__crowdface.galleryLoads), loads, "the unchanged gallery was not loaded again");
    // The busts' own materials load whole: the irises are textures embedded in the GLB, which
    // the page's content security policy must let three.js read.
    assert.deepEqual(consoleErrors.filter((t) => /texture|Content Security Policy/.test(t)), []);
    const pick = members[1];  // front row: nothing stands before it
    const point = await page.evaluate((id) => window.__crowdface.galleryPoint(id), pick);
    assert.ok(point, `no bust for ${pick} in the gallery`);
    await page.mouse.click(point.x, point.y);
    await page.waitForFunction((id) => !document.querySelector("#tab-browser").hidden
      && document.querySelector("#member-list li.selected")?.dataset.id === id, pick, { timeout: 30_000 });

    // Restart the studio: the edit persisted.
    await stop(studio);
    studio = await startStudio(root, port);
    await page.goto(url);
    await page.waitForFunction(() => window.__crowdface.ready, null, { timeout: 60_000 });
    await page.click(`#member-list li[data-id="${memberId}"]`);
    await page.waitForFunction((id) => document.querySelector("#status").textContent.startsWith(id), memberId);
    const after = Number(await page.locator('.mrow[data-id="ch-ch"] input[type="number"]').inputValue());
    assert.ok(Math.abs(after - shownValue) < 0.15, `after restart ${after}, before ${shownValue}`);

    // Where a face stands: each row gives mm, the norm's mean and SD, and the z-score. A typed
    // face height of 300 mm is limited to 4 SD with a message (no torn mouth), marked beyond 3 SD,
    // and the out-of-range filter finds it.
    const faceHeight = page.locator('.mrow[data-id="n-gn"]');
    assert.match(await faceHeight.locator(".stats").textContent(), /mm · norm \d+\.\d ± \d+\.\d mm · z [+-]\d/);
    await faceHeight.locator('input[type="number"]').fill("300");
    await faceHeight.locator('input[type="number"]').press("Enter");
    // The first save after the restart builds the body solver's Jacobian in the fresh server
    // and solves a 4 SD face and its body: allow it a minute on a loaded 2-core machine.
    try {
      await page.waitForFunction(() => document.querySelector("#status").textContent.includes("limited to")
        || document.querySelector("#status").className === "error", null, { timeout: 60_000 });
    } catch (e) {
      console.log("status when the limit did not come:", await page.locator("#status").textContent(), "n-gn:",
        await page.locator('.mrow[data-id="n-gn"] input[type="number"]').inputValue());
      throw e;
    }
    assert.notEqual(await page.locator("#status").getAttribute("class"), "error", await page.locator("#status").textContent());
    const limitedTo = Number(await page.locator('.mrow[data-id="n-gn"] input[type="number"]').inputValue());
    assert.ok(limitedTo < 200, `300 mm was limited, to ${limitedTo} mm`);
    assert.match(await page.locator('.mrow[data-id="n-gn"] .stats').textContent(), /z \+4\.0/);
    assert.ok((await page.locator('.mrow[data-id="n-gn"]').getAttribute("class")).includes("z3"), "4 SD is beyond 3 SD");
    await page.check("#out-of-range");
    const outliers = await page.locator("#measure-panel .mrow").evaluateAll((rows) => rows.map((r) => r.dataset.id));
    assert.ok(outliers.includes("n-gn") && outliers.length < 20, `out-of-range rows: ${outliers}`);
    await page.screenshot({ path: join(artifacts, "studio-out-of-range.png") });
    await page.uncheck("#out-of-range");

    // A typed value is unsaved until the server has it (leaving the page then asks first), and a
    // value that is no length is refused on the spot, the field showing what is kept.
    const width = page.locator('.mrow[data-id="ch-ch"] input[type="number"]');
    await width.fill(String(Number(await width.inputValue()) + 0.5));
    await width.press("Enter");
    assert.equal(await page.evaluate(() => window.__crowdface.unsaved()), true);
    await page.waitForFunction(() => !window.__crowdface.unsaved() && document.querySelector("#status").textContent.startsWith("saved"));
    const keptWidth = await width.inputValue();
    // The row tells what the saved mesh measures, not what the one before it did.
    const onTheMesh = Number(/on the mesh ([\d.]+) mm/.exec(await page.textContent('.mrow[data-id="ch-ch"] .stats'))[1]);
    assert.ok(Math.abs(onTheMesh - Number(keptWidth)) < 0.5, `ch-ch asked ${keptWidth}, the row says on the mesh ${onTheMesh}`);
    // Ctrl+Z undoes that edit and Ctrl+Shift+Z redoes it; the buttons say when there is nothing to do.
    assert.equal(await page.locator("#undo").isDisabled(), false);
    await page.evaluate(() => document.activeElement.blur());
    await page.keyboard.press("Control+z");
    await page.waitForFunction((v) => document.querySelector('.mrow[data-id="ch-ch"] input[type="number"]').value !== v
      && document.querySelector("#status").textContent.startsWith("saved"), keptWidth);
    assert.equal(await page.locator("#redo").isDisabled(), false);
    await page.keyboard.press("Control+Shift+z");
    await page.waitForFunction((v) => document.querySelector('.mrow[data-id="ch-ch"] input[type="number"]').value === v
      && document.querySelector("#status").textContent.startsWith("saved"), keptWidth);
    assert.equal(await page.locator("#redo").isDisabled(), true);
    // The history is the member's, kept across a reload: Undo still takes the edit back.
    const editedMember = await page.locator("#member-list li.selected").getAttribute("data-id");
    await page.reload();
    await page.waitForFunction(() => window.__crowdface.ready, null, { timeout: 60_000 });
    assert.equal(await page.locator("#member-list li.selected").getAttribute("data-id"), editedMember, "a reload reopens the member");
    await page.click(`#member-list li[data-id="${editedMember}"]`);
    await page.waitForFunction((id) => document.querySelector("#status").textContent.startsWith(id), editedMember);
    assert.equal(await page.locator("#undo").isDisabled(), false, "undo history survives a reload");
    await page.click("#undo");
    await page.waitForFunction((v) => document.querySelector('.mrow[data-id="ch-ch"] input[type="number"]').value !== v
      && document.querySelector("#status").textContent.startsWith("saved"), keptWidth);
    await page.click("#redo");
    await page.waitForFunction((v) => document.querySelector('.mrow[data-id="ch-ch"] input[type="number"]').value === v
      && document.querySelector("#status").textContent.startsWith("saved"), keptWidth);
    // A value the server refuses goes back to the saved one, and the next edit still saves.
    await width.fill("1e9");
    await width.press("Enter");
    await page.waitForFunction(() => document.querySelector("#status").className === "error"
      && document.querySelector("#status").textContent.startsWith("not saved"));
    await page.waitForFunction((v) => document.querySelector('.mrow[data-id="ch-ch"] input[type="number"]').value === v, keptWidth);
    const retried = (Number(keptWidth) + 0.2).toFixed(1);
    await width.fill(retried);
    await width.press("Enter");
    await page.waitForFunction(() => document.querySelector("#status").textContent.startsWith("saved"));
    await width.fill("-5");
    await width.press("Enter");
    await page.waitForFunction(() => document.querySelector("#status").className === "error"
      && document.querySelector("#status").textContent.includes("positive number"));
    assert.equal(await width.inputValue(), retried);
    // The row's words say the kept value too, not the refused one.
    const words = await page.textContent('.mrow[data-id="ch-ch"] .stats');
    assert.ok(words.startsWith(`${retried} mm`), `after a refused -5 the row says "${words}"`);
    // A row's own reset puts its sampled value back, one step of the history like any change.
    const openMember = await page.locator("#member-list li.selected").getAttribute("data-id");
    const sampledWidth = await page.evaluate(async (id) => (await (await fetch(`/api/crowds/e2e/members/${id}`)).json())
      .measurements.find((r) => r.id === "ch-ch").sampled, openMember);
    await page.click('.mrow[data-id="ch-ch"] .reset');
    await page.waitForFunction(() => document.querySelector("#status").textContent.startsWith("reset ch-ch of"));
    assert.ok(Math.abs(Number(await width.inputValue()) - sampledWidth) < 0.05, `reset to ${await width.inputValue()}, sampled ${sampledWidth}`);
    await page.click("#undo");
    await page.waitForFunction((v) => document.querySelector('.mrow[data-id="ch-ch"] input[type="number"]').value === v
      && document.querySelector("#status").textContent.startsWith("saved"), retried);

    // The member's body: a typed stature is met on the mesh (the server solves MakeHuman's
    // body targets), and the body's picture shows it.
    const statureInput = page.locator('.mrow[data-body="stature"] input[type="number"]');
    const wanted = (Number(await statureInput.inputValue()) + 50).toFixed(1);
    await statureInput.fill(wanted);
    await statureInput.press("Enter");
    await page.waitForFunction((v) => document.querySelector('.mrow[data-body="stature"] input[type="number"]')?.value === v
      && document.querySelector("#status").textContent.includes("body to crowd.json"), wanted, { timeout: 30_000 });
    const statureText = await page.locator('.mrow[data-body="stature"] .stats').textContent();
    const onMesh = Number(statureText.match(/on the mesh ([\d.]+) mm/)[1]);
    assert.ok(Math.abs(onMesh - Number(wanted)) <= 2, statureText);
    await page.waitForFunction(() => document.querySelector("#body-picture")?.complete
      && document.querySelector("#body-picture").naturalWidth > 100, null, { timeout: 30_000 });
    await page.locator("#body-panel").screenshot({ path: join(artifacts, "studio-body.png") });
    // A body edit is a step of the history like a face edit: Undo puts the stature back, Redo
    // the typed one.
    const statureWas = (Number(wanted) - 50).toFixed(1);
    const statureShows = (v) => document.querySelector('.mrow[data-body="stature"] input[type="number"]')?.value === v
      && document.querySelector("#status").textContent.includes("body to crowd.json");
    const storedStature = (id) => savedDoc().members.find((m) => m.id === id).body_requested[0];
    const shapedMember = await page.locator("#member-list li.selected").getAttribute("data-id");
    await page.click("#undo");
    await page.waitForFunction(statureShows, statureWas, { timeout: 30_000 });
    assert.ok(Math.abs(storedStature(shapedMember) - Number(statureWas)) < 0.05, `undone: ${storedStature(shapedMember)}`);
    await page.click("#redo");
    await page.waitForFunction(statureShows, wanted, { timeout: 30_000 });
    assert.ok(Math.abs(storedStature(shapedMember) - Number(wanted)) < 0.05, `redone: ${storedStature(shapedMember)}`);
    // Reset draws the body again with the face: one step, whose Undo brings the typed stature back.
    await page.click("#reset-member");
    await page.waitForFunction(() => document.querySelector("#status").textContent.startsWith("reset "), null, { timeout: 60_000 });
    assert.ok(Math.abs(storedStature(shapedMember) - Number(wanted)) > 1, "the reset redrew the stature");
    await page.click("#undo");
    await page.waitForFunction(statureShows, wanted, { timeout: 60_000 });
    assert.ok(Math.abs(storedStature(shapedMember) - Number(wanted)) < 0.05, `reset undone: ${storedStature(shapedMember)}`);
    // A stature typed, then another member opened at once: the body is saved on the member it
    // was typed on (the change waits its turn in the one chain of saves), the other shows its own.
    const bodyMember = await page.locator("#member-list li.selected").getAttribute("data-id");
    const nextMember = await page.locator("#member-list li:not(.selected)").first().getAttribute("data-id");
    const stature = (doc, id) => doc.members.find((m) => m.id === id).body_requested[0];
    const secondStature = (Number(wanted) - 30).toFixed(1);
    await statureInput.fill(secondStature);
    await statureInput.press("Enter");
    await page.click(`#member-list li[data-id="${nextMember}"]`);
    await page.waitForFunction((id) => document.querySelector("#status").textContent.startsWith(id), nextMember, { timeout: 60_000 });
    const afterBodySwitch = savedDoc();
    assert.ok(Math.abs(stature(afterBodySwitch, bodyMember) - Number(secondStature)) < 0.05,
      `${bodyMember} stature ${stature(afterBodySwitch, bodyMember)}, typed ${secondStature}`);
    assert.ok(Math.abs(Number(await statureInput.inputValue()) - stature(afterBodySwitch, nextMember)) < 0.05,
      `${nextMember}'s row shows ${await statureInput.inputValue()}, its own stature is ${stature(afterBodySwitch, nextMember)}`);

    // "Randomize facial measures" off (thesis Fig. E.1): members at their population's mean.
    await page.click('button[data-tab="new"]');
    await page.fill('input[name="name"]', "average");
    await page.fill('input[name="size"]', "4");
    await page.uncheck('input[name="randomize_faces"]');
    // The first population's members draw from the three lightest skin tones only.
    const firstPop = await mixInputs.nth(0).getAttribute("data-pop");
    await page.fill(`input[data-skin-to="${firstPop}"]`, "3");
    await page.click("#generate");
    await page.waitForFunction(() => document.querySelector("#generate-message").textContent === "generated average"
      && !document.querySelector("#tab-browser").hidden && document.querySelector("#status").textContent.includes(":"), null, { timeout: 120_000 });
    const averageSpec = JSON.parse(readFileSync(join(root, "average", "crowd.json"), "utf8")).spec;
    assert.equal(averageSpec.randomize_faces, false);
    assert.equal(averageSpec.palette.populations[firstPop].skin.length, 3, "the form's skin range reached the crowd");
    // A long generation can be cancelled from the page, and leaves no crowd behind.
    await page.click('button[data-tab="new"]');
    await page.fill(`input[data-skin-to="${firstPop}"]`, "10");
    await page.check('input[name="randomize_faces"]');
    await page.fill('input[name="name"]', "cancelled");
    await page.fill('input[name="size"]', "3000");
    await page.click("#generate");
    await page.waitForSelector("#cancel-generate:not([hidden])");
    await page.click("#cancel-generate");
    await page.waitForFunction(() => document.querySelector('.error[data-field="name"]').textContent.includes("cancelled"), null, { timeout: 60_000 });
    assert.ok(!existsSync(join(root, "cancelled", "crowd.json")), "a cancelled generation leaves no crowd");
    assert.equal(await page.locator("#generate").isDisabled(), false);
    await page.click('button[data-tab="browser"]');

    // The server goes away mid-edit: the page says so plainly instead of looking saved.
    await stop(studio);
    const typed = page.locator('.mrow[data-id="al-al"] input[type="number"]');
    await typed.fill(String(Number(await typed.inputValue()) + 1));
    await typed.press("Enter");
    await page.waitForFunction(() => document.querySelector("#status").className === "error"
      && document.querySelector("#status").textContent.includes("did not answer"), null, { timeout: 30_000 });
    await page.screenshot({ path: join(artifacts, "studio-server-gone.png") });
    studio = await startStudio(root, port);
  } finally {
    await browser.close();
    await stop(studio);
  }
});
