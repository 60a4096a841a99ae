#!/usr/bin/env node
// Loads a rigged member GLB with three.js's own GLTFLoader (no browser), nods its head bone
// and reports how far the skinned vertices move, so tests judge the skin as an engine sees it;
// then sets one morph target (MORPH, e.g. jawOpen) to 1 on every part and reports how far it
// moves each part, as three.js blends it (relative glTF targets, added to the rest positions).
//
//   node studio/web/scripts/pose-rigged.mjs FILE.glb BONE DEGREES [MORPH]
//
// Prints one JSON object: the bone count, how many skin vertices the bone turn moves (over
// 1 mm), the largest move (metres), the largest move of a vertex below 5 cm (the feet), the
// parts (material names), the morph target names and the morph's largest move per part.

import { readFile } from "node:fs/promises";
import * as THREE from "three";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";
import { withoutTextures } from "./glb-node.mjs";

const [file, boneName, degrees, morphName] = process.argv.slice(2);
if (!file || !boneName || degrees === undefined) {
  console.error("usage: pose-rigged.mjs FILE.glb BONE DEGREES");
  process.exit(2);
}
const buffer = withoutTextures(new Uint8Array(await readFile(file)));
const gltf = await new Promise((resolve, reject) => new GLTFLoader().parse(buffer, "", resolve, reject));
let mesh = null;
const parts = [];
gltf.scene.traverse((o) => {
  if (!o.isSkinnedMesh) return;
  parts.push(o);
  if (o.material.name === "crowdface_skin") mesh = o;
});
if (!mesh) {
  console.log(JSON.stringify({ error: "no skinned mesh" }));
  process.exit(1);
}
const skinnedPositions = () => {
  gltf.scene.updateMatrixWorld(true);
  mesh.skeleton.update();
  const pos = mesh.geometry.attributes.position;
  const out = new Float64Array(pos.count * 3);
  const v = new THREE.Vector3();
  for (let i = 0; i < pos.count; i++) {
    v.fromBufferAttribute(pos, i);
    mesh.applyBoneTransform(i, v);
    v.applyMatrix4(mesh.matrixWorld);
    out.set([v.x, v.y, v.z], i * 3);
  }
  return out;
};
const rest = skinnedPositions();
const bone = mesh.skeleton.bones.find((b) => b.name === boneName);
if (!bone) {
  console.log(JSON.stringify({ error: `no bone ${boneName}` }));
  process.exit(1);
}
bone.rotateX(THREE.MathUtils.degToRad(Number(degrees)));
const posed = skinnedPositions();
let moved = 0, maxMove = 0, maxFeet = 0;
const raw = mesh.geometry.attributes.position;
for (let i = 0; i < raw.count; i++) {
  const d = Math.hypot(posed[3 * i] - rest[3 * i], posed[3 * i + 1] - rest[3 * i + 1], posed[3 * i + 2] - rest[3 * i + 2]);
  if (d > 0.001) moved++;
  maxMove = Math.max(maxMove, d);
  if (rest[3 * i + 1] < 0.05) maxFeet = Math.max(maxFeet, d);
}
let restError = 0;
for (let i = 0; i < raw.count; i++) {
  restError = Math.max(restError, Math.abs(rest[3 * i] - raw.getX(i)), Math.abs(rest[3 * i + 1] - raw.getY(i)),
    Math.abs(rest[3 * i + 2] - raw.getZ(i)));
}
const morphMove = {};
for (const part of parts) {
  const index = part.morphTargetDictionary ? part.morphTargetDictionary[morphName] : undefined;
  if (index === undefined) continue;
  part.morphTargetInfluences[index] = 1;
  const delta = part.geometry.morphAttributes.position[index];
  const used = new Set(part.geometry.index.array);
  let most = 0;
  for (const i of used) most = Math.max(most, Math.hypot(delta.getX(i), delta.getY(i), delta.getZ(i)));
  morphMove[part.material.name] = most * part.morphTargetInfluences[index];
}
console.log(JSON.stringify({
  bones: mesh.skeleton.bones.length, vertices: raw.count, moved, maxMove, maxFeet, restError,
  parts: parts.map((p) => p.material.name), morphTargets: Object.keys(mesh.morphTargetDictionary ?? {}),
  morphMove,
}));
