#!/usr/bin/env node
// Runs the Khronos glTF validator over GLB files, so crowdface's exports are judged by the
// reference implementation rather than by crowdface's own reader.
//
//   node studio/web/scripts/validate-gltf.mjs FILE.glb [FILE.glb ...]
//
// Prints one JSON object per file (one per line, so callers can parse line by line).
// Exit status: 0 when every file has no errors and no warnings, 1 otherwise, 2 on bad usage.

import { readFile } from "node:fs/promises";
import { basename } from "node:path";
import validator from "gltf-validator";

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error("usage: validate-gltf.mjs FILE.glb [FILE.glb ...]");
  process.exit(2);
}

const SEVERITY = ["error", "warning", "info", "hint"];

// A GLB from crowdface carries its buffer inside; any external reference is a defect, and
// rejecting the load makes the validator report it instead of silently skipping it.
const noExternalResources = (uri) => Promise.reject(new Error(`external resource not allowed: ${uri}`));

let failed = false;
for (const file of files) {
  let line;
  try {
    const bytes = new Uint8Array(await readFile(file));
    const report = await validator.validateBytes(bytes, {
      uri: basename(file),
      format: "glb",
      maxIssues: 0, // unlimited: a truncated list would hide the messages we report back
      writeTimestamp: false,
      externalResourceFunction: noExternalResources,
    });
    const issues = report.issues;
    line = {
      file,
      validatorVersion: report.validatorVersion,
      errors: issues.numErrors,
      warnings: issues.numWarnings,
      infos: issues.numInfos,
      hints: issues.numHints,
      truncated: issues.truncated,
      messages: issues.messages.map((m) => ({
        code: m.code,
        severity: SEVERITY[m.severity] ?? String(m.severity),
        pointer: m.pointer,
        offset: m.offset,
        message: m.message,
      })),
    };
    if (issues.numErrors > 0 || issues.numWarnings > 0) failed = true;
  } catch (err) {
    // The validator rejects only when it cannot even parse the container; count that as an error.
    line = { file, errors: 1, warnings: 0, infos: 0, hints: 0, messages: [
      { code: "VALIDATOR_REJECTED", severity: "error", message: String(err?.message ?? err) }] };
    failed = true;
  }
  console.log(JSON.stringify(line));
}
process.exit(failed ? 1 : 0);
