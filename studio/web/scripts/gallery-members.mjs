#!/usr/bin/env node
// Loads a gallery GLB with three.js's own GLTFLoader (no browser) and lists every member as an
// engine draws it: a bust node of its own, or one instance of a cluster's shared bust
// (EXT_mesh_gpu_instancing, which GLTFLoader turns into an InstancedMesh), with the centre of
// its bounding box in world space (metres). Tests compare it with the crowd; benchmarks read
// the parse time.
//
//   node studio/web/scripts/gallery-members.mjs GALLERY.glb
//
// Prints one JSON object: parseMs, drawCalls (meshes drawn), members {id: [x, y, z]}.

import { readFile } from "node:fs/promises";
import * as THREE from "three";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";
import { withoutTextures } from "./glb-node.mjs";

const [file] = process.argv.slice(2);
if (!file) {
  console.error("usage: gallery-members.mjs GALLERY.glb");
  process.exit(2);
}
const data = await readFile(file);
const started = performance.now();
const gltf = await new Promise((resolve, reject) =>
  new GLTFLoader().parse(withoutTextures(new Uint8Array(data)), "", resolve, reject));
const parseMs = performance.now() - started;
gltf.scene.updateMatrixWorld(true);

const members = {};
let drawCalls = 0;
const box = new THREE.Box3();
const matrix = new THREE.Matrix4();
for (const node of gltf.scene.children) {
  const meshes = [];
  node.traverse((o) => { if (o.isMesh) meshes.push(o); });
  drawCalls += meshes.length;
  const ids = node.userData.members;
  if (!ids) {  // a member's own bust: its parts are the node's meshes
    members[node.userData.member ?? node.name] = new THREE.Box3().setFromObject(node).getCenter(new THREE.Vector3()).toArray();
    continue;
  }
  // A cluster: instance k of every part is member ids[k]; the parts together make its bust.
  ids.forEach((id, k) => {
    const whole = new THREE.Box3();
    for (const mesh of meshes) {
      if (!mesh.isInstancedMesh) throw new Error(`cluster ${node.name}: part ${mesh.name} is not instanced`);
      if (mesh.count !== ids.length) throw new Error(`cluster ${node.name}: ${mesh.count} instances, ${ids.length} members`);
      mesh.geometry.computeBoundingBox();
      mesh.getMatrixAt(k, matrix);
      box.copy(mesh.geometry.boundingBox).applyMatrix4(matrix).applyMatrix4(mesh.matrixWorld);
      whole.union(box);
    }
    members[id] = whole.getCenter(new THREE.Vector3()).toArray();
  });
}
console.log(JSON.stringify({ parseMs, drawCalls, members }));
