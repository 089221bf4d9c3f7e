// Validate glTF / GLB files with the Khronos glTF validator (npm "gltf-validator").
// Usage: node tests/gltf_validate.js FILE...   -> prints one JSON array of reports.
// Exit 0 when it ran (whatever the reports say), 2 when the package is missing.
"use strict";
const fs = require("fs");
const path = require("path");
let validator;
try {
  validator = require("gltf-validator");
} catch (e) {
  process.stderr.write("gltf-validator is not installed (run `npm ci` at the repo root)\n");
  process.exit(2);
}
async function main() {
  const reports = [];
  for (const file of process.argv.slice(2)) {
    const full = path.resolve(file);
    const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(full)), {
      uri: path.basename(full),
      maxIssues: 100,
      externalResourceFunction: (uri) =>
        new Promise((resolve, reject) => {
          fs.readFile(path.resolve(path.dirname(full), decodeURIComponent(uri)), (err, data) =>
            err ? reject(err.toString()) : resolve(new Uint8Array(data)));
        }),
    });
    report.file = full;
    reports.push(report);
  }
  process.stdout.write(JSON.stringify(reports) + "\n");
}
main().catch((e) => { process.stderr.write(String(e) + "\n"); process.exit(1); });
