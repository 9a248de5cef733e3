// Browser check of the live web view (/ui) against a running cylindtrack service.
//
//   node tests/ui/check.mjs --base http://127.0.0.1:PORT --session ID [--key KEY] [--screenshots DIR]
//
// Protocol with the caller: once the page shows the session's stream as live this
// prints READY on stdout, then reads one line of JSON from stdin:
//   {"last_frame": n, "track_count": k, "crossing_id": id, "crossing_frame": f}
// and checks the page against it. Prints OK and exits 0, or FAIL: ... on stderr and exits 1.
import { chromium } from 'playwright-core';
import fs from 'node:fs';
import path from 'node:path';

const GLOBAL_TIMEOUT_MS = 90_000;
let browser = null;
const WAIT_MS = 20_000;

function parseArgs(argv) {
  const out = {};
  for (let i = 0; i < argv.length; i++) {
    const a = argv[i];
    if (!a.startsWith('--')) throw new Error(`unexpected argument ${a}`);
    const v = argv[i + 1];
    if (v === undefined || v.startsWith('--')) throw new Error(`${a} needs a value`);
    out[a.slice(2)] = v;
    i++;
  }
  return out;
}

class Fail extends Error {}
const fail = (msg) => { throw new Fail(msg); };

function readLine() {
  return new Promise((resolve, reject) => {
    let buf = '';
    const onData = (chunk) => {
      buf += chunk;
      const i = buf.indexOf('\n');
      if (i >= 0) { done(); resolve(buf.slice(0, i)); }
    };
    const onEnd = () => { done(); buf.trim() ? resolve(buf) : reject(new Fail('stdin closed before the expectations line')); };
    const done = () => { process.stdin.off('data', onData); process.stdin.off('end', onEnd); process.stdin.pause(); };
    process.stdin.setEncoding('utf8');
    process.stdin.on('data', onData);
    process.stdin.on('end', onEnd);
    process.stdin.resume();
  });
}

const writeOut = (s) => new Promise((ok) => process.stdout.write(s, ok));

// Waits for fn(arg) in the page to return a truthy value; on timeout fails with
// what(last value seen by probe(arg)).
async function waitFor(page, what, fn, arg, probe, timeout = WAIT_MS) {
  try {
    return await (await page.waitForFunction(fn, arg, { timeout, polling: 100 })).jsonValue();
  } catch (e) {
    if (!(e && e.name === 'TimeoutError')) throw e;
    const seen = probe ? await page.evaluate(probe, arg).catch((err) => `<${err.message}>`) : '<nothing>';
    fail(`${what} within ${timeout / 1000} s; seen ${JSON.stringify(seen)}`);
  }
}

async function main() {
  const args = parseArgs(process.argv.slice(2));
  if (!args.base || !args.session) fail('usage: check.mjs --base URL --session ID [--key KEY] [--screenshots DIR]');
  const base = args.base.replace(/\/+$/, '');
  const sid = args.session;
  const shots = args.screenshots;
  if (shots) fs.mkdirSync(shots, { recursive: true });

  browser = await chromium.launch({
    executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
    headless: true,
    args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync'],
  });
  const pageErrors = [];
  const consoleErrors = [];
  try {
    const page = await browser.newPage({ viewport: { width: 1400, height: 1000 } });
    page.on('pageerror', (e) => pageErrors.push(String(e && e.stack || e)));
    page.on('console', (m) => { if (m.type() === 'error') consoleErrors.push(m.text()); });
    const checkPageErrors = () => { if (pageErrors.length) fail(`uncaught page error: ${pageErrors[0]}`); };

    const url = `${base}/ui${args.key ? `#key=${encodeURIComponent(args.key)}` : ''}`;
    await page.goto(url, { waitUntil: 'load', timeout: WAIT_MS });
    const rowSel = `#sessions tr[data-session-id="${CSS.escape(sid)}"]`;
    await waitFor(page, `sessions table row ${rowSel}`, (s) => !!document.querySelector(s), rowSel,
      () => [...document.querySelectorAll('#sessions tr[data-session-id]')].map((r) => r.dataset.sessionId)
        .concat(document.querySelector('#error')?.textContent || []));
    await page.click(rowSel);
    await waitFor(page, '#status data-state "live"', () => document.querySelector('#status')?.dataset.state === 'live', null,
      () => document.querySelector('#status')?.dataset.state);
    checkPageErrors();

    await writeOut('READY\n');
    const line = await readLine();
    let exp;
    try { exp = JSON.parse(line); } catch { fail(`expectations line is not JSON: ${line}`); }
    for (const k of ['last_frame', 'track_count', 'crossing_id']) {
      if (exp[k] === undefined || exp[k] === null) fail(`expectations line lacks ${k}: ${line}`);
    }

    // One snapshot of the hooks, taken at the moment data-frame reaches last_frame.
    const snap = await waitFor(page, `#status data-frame == ${exp.last_frame}`,
      ({ last, cid }) => {
        const st = document.querySelector('#status');
        if (st?.dataset.frame !== String(last)) return null;
        const lis = [...document.querySelectorAll('#strip-tracks li')];
        const crossings = [...document.querySelectorAll('#seam-crossings li')]
          .filter((li) => li.dataset.trackId === String(cid)).map((li) => li.dataset.frame);
        return {
          frame: st.dataset.frame,
          li: lis.length,
          count: document.querySelector('#track-count')?.textContent.trim(),
          sameId: lis.filter((li) => li.dataset.trackId === String(cid)).length,
          crossings,
        };
      }, { last: exp.last_frame, cid: exp.crossing_id },
      () => document.querySelector('#status')?.dataset.frame);
    if (snap.li !== Number(exp.track_count)) fail(`#strip-tracks li: expected ${exp.track_count}, seen ${snap.li}`);
    if (snap.count !== String(exp.track_count)) fail(`#track-count: expected ${exp.track_count}, seen ${JSON.stringify(snap.count)}`);
    if (!snap.crossings.length) fail(`#seam-crossings li[data-track-id="${exp.crossing_id}"]: expected one, seen none`);
    if (exp.crossing_frame !== undefined && exp.crossing_frame !== null && !snap.crossings.includes(String(exp.crossing_frame))) {
      process.stderr.write(`note: crossing of ${exp.crossing_id} listed at frame(s) ${snap.crossings.join(',')}, caller said ${exp.crossing_frame}\n`);
    }
    if (snap.sameId > 1) fail(`track ${exp.crossing_id} in #strip-tracks: expected at most 1 li, seen ${snap.sameId}`);

    await waitFor(page, `${rowSel} td.tracks shows a number >= 0`,
      (s) => /^\d+$/.test(document.querySelector(`${s} td.tracks`)?.textContent.trim() || ''), rowSel,
      (s) => document.querySelector(`${s} td.tracks`)?.textContent);
    checkPageErrors();

    if (shots) await page.screenshot({ path: path.join(shots, 'ui-session.png'), fullPage: true });

    await page.click('#show-map');
    const robotSel = `#map-robots li[data-session-id="${CSS.escape(sid)}"]`;
    await waitFor(page, `map robot ${robotSel}`, (s) => !!document.querySelector(s), robotSel,
      () => [...document.querySelectorAll('#map-robots li')].map((li) => li.dataset.sessionId));
    await waitFor(page, '#map-track-count > 0',
      () => Number(document.querySelector('#map-track-count')?.textContent) > 0, null,
      () => document.querySelector('#map-track-count')?.textContent);
    // The fleet fuser's people, from /v1/fleet/events, on the same map.
    await waitFor(page, '#map-fleet-count > 0',
      () => Number(document.querySelector('#map-fleet-count')?.textContent) > 0, null,
      () => document.querySelector('#map-fleet-count')?.textContent);
    if (shots) await page.screenshot({ path: path.join(shots, 'ui-map.png'), fullPage: true });
    checkPageErrors();
  } finally {
    if (consoleErrors.length) process.stderr.write(`console errors (${consoleErrors.length}):\n  ${consoleErrors.slice(0, 10).join('\n  ')}\n`);
    await browser.close().catch(() => {});
  }
}

// CSS.escape for node (the selectors are built here, matched in the page).
const CSS = {
  escape: (s) => String(s).replace(/["\\]/g, '\\$&').replace(/\n/g, '\\a '),
};

const timer = setTimeout(() => {
  process.stderr.write(`FAIL: global timeout of ${GLOBAL_TIMEOUT_MS / 1000} s\n`);
  const closing = browser ? browser.close().catch(() => {}) : Promise.resolve();
  Promise.race([closing, new Promise((ok) => setTimeout(ok, 5000))]).finally(() => process.exit(1));
}, GLOBAL_TIMEOUT_MS);

main().then(async () => {
  clearTimeout(timer);
  await writeOut('OK\n');
  process.exit(0);
}, (e) => {
  clearTimeout(timer);
  process.stderr.write(`FAIL: ${e instanceof Fail ? e.message : (e && e.stack) || e}\n`);
  process.exit(1);
});
