// Serves tests/viz/scene.html, three.js and one decoded scene on a local
// port, opens the page in Debian's headless Chromium through playwright-core
// and saves a screenshot.
//
// usage: node screenshot.cjs SCENE.json OUT.png [CHROMIUM]
//
// Prints the page's counts of what it drew as JSON on stdout.
"use strict";

const fs = require("fs");
const http = require("http");
const path = require("path");
const { chromium } = require("playwright-core");

const [sceneJson, outPng, browser = "/usr/bin/chromium"] = process.argv.slice(2);
const three = path.join(path.dirname(require.resolve("three")), ".."); // node_modules/three
const files = {
  "/scene.html": [path.join(__dirname, "scene.html"), "text/html"],
  "/scene.json": [sceneJson, "application/json"],
};

const server = http.createServer((req, res) => {
  if (req.url === "/favicon.ico") {
    res.writeHead(204);
    res.end();
    return;
  }
  let file = files[req.url];
  if (!file && req.url.startsWith("/three/") && !req.url.includes("..")) {
    file = [path.join(three, "build", req.url.slice("/three/".length)), "text/javascript"];
  }
  if (!file || !fs.existsSync(file[0])) {
    res.writeHead(404);
    res.end();
    return;
  }
  res.writeHead(200, { "content-type": file[1] });
  res.end(fs.readFileSync(file[0]));
});

(async () => {
  await new Promise((ok) => server.listen(0, "127.0.0.1", ok));
  const port = server.address().port;
  const b = await chromium.launch({
    executablePath: browser,
    args: [
      "--headless=new",
      "--no-sandbox",
      "--disable-gpu",
      "--use-angle=swiftshader",
      "--enable-unsafe-swiftshader",
      "--disable-quic",
      "--no-first-run",
      "--disable-background-networking",
      "--disable-component-update",
      "--disable-sync",
    ],
  });
  try {
    const page = await b.newPage({ viewport: { width: 900, height: 900 } });
    const errors = [];
    page.on("pageerror", (e) => errors.push(String(e)));
    page.on("console", (m) => m.type() === "error" && errors.push(m.text()));
    await page.goto(`http://127.0.0.1:${port}/scene.html`);
    await page.waitForFunction(() => window.__rendered === true, null, { timeout: 30000 });
    await page.screenshot({ path: outPng });
    const stats = await page.evaluate(() => window.__stats);
    process.stdout.write(JSON.stringify({ stats, errors }) + "\n");
  } finally {
    await b.close();
    server.close();
  }
})().catch((e) => {
  process.stderr.write(String(e && e.stack ? e.stack : e) + "\n");
  process.exit(1);
});
