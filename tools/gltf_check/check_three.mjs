// Load a talkface .glb with three.js's GLTFLoader in Node and play its "speech" animation.
//
//   cd /tmp/threecheck && npm install three          (three is resolved from the current dir)
//   node /work/main/tools/gltf_check/check_three.mjs FILE.glb
//
// Checks one mesh, its vertex count, morphTargetInfluences length == K, morphTargetDictionary
// == mesh.extras.targetNames, the clip's duration; then steps an AnimationMixer with
// mixer.update to a few times, applies the morph targets on the CPU (position + sum_k w_k
// target_k) and compares with the same computed from the file by pygltflib
// (check_blender.py --reference, run with $PYTHON, default /work/main/.venv/bin/python).
// Loader warnings (console.warn/error during parse) are listed. Exit status 1 on a failed check.
// No polyfills: Node >= 18 has TextDecoder, and a file without images needs no self/DOM.

import { execFileSync } from 'node:child_process';
import { existsSync, readFileSync } from 'node:fs';
import path from 'node:path';
import { fileURLToPath, pathToFileURL } from 'node:url';

const here = path.dirname(fileURLToPath(import.meta.url));
const nm = path.join(process.cwd(), 'node_modules', 'three');
// the same files GLTFLoader.js's own `import ... from 'three'` resolves to
const THREE = await import(pathToFileURL(path.join(nm, 'build/three.module.js')));
const { GLTFLoader } = await import(pathToFileURL(path.join(nm, 'examples/jsm/loaders/GLTFLoader.js')));
const version = JSON.parse(readFileSync(path.join(nm, 'package.json'))).version;

const file = process.argv[2] ?? '/tmp/glbcheck/utt0313.glb';
const failed = [];
function check(ok, what) {
	console.log((ok ? 'ok    ' : 'FAIL  ') + what);
	if (!ok) failed.push(what);
}

console.log(`three ${version} (REVISION ${THREE.REVISION}), node ${process.version}`);
const warnings = [];
const [warn, error] = [console.warn, console.error];
console.warn = (...a) => warnings.push('warn: ' + a.join(' '));
console.error = (...a) => warnings.push('error: ' + a.join(' '));
const buf = readFileSync(file);
const data = buf.buffer.slice(buf.byteOffset, buf.byteOffset + buf.byteLength);
let gltf;
try {
	gltf = await new Promise((resolve, reject) => new GLTFLoader().parse(data, '', resolve, reject));
} finally {
	[console.warn, console.error] = [warn, error];
}
console.log(`loader warnings: ${warnings.length}`);
for (const w of warnings) console.log('  ' + w);

const meshes = [];
gltf.scene.traverse((o) => { if (o.isMesh) meshes.push(o); });
check(meshes.length === 1, `meshes: ${meshes.map((m) => m.name)}`);
const mesh = meshes[0];
const geom = mesh.geometry;
const pos = geom.attributes.position;
const morphs = geom.morphAttributes.position ?? [];

// the reference from the file alone, at the times the mixer is stepped to
const times = [0, 1 / 60, 0.5, 1.0, 1.37, 1.5 + 1 / 90, 2.0, 2.5, 2.7];
const python = process.env.PYTHON ?? (existsSync('/work/main/.venv/bin/python') ? '/work/main/.venv/bin/python' : 'python3');
const probe = JSON.parse(execFileSync(python, [path.join(here, 'check_blender.py'), '--reference', file, '0'], { maxBuffer: 1 << 28 }));
const [tb, te] = probe.times.slice(-2); // between the last two keys, the last key, past the end
times.push((tb + te) / 2, probe.duration, probe.duration + 0.3);
const ref = JSON.parse(execFileSync(python, [path.join(here, 'check_blender.py'), '--reference', file, ...times.map(String)], { maxBuffer: 1 << 28 }));

const k = ref.targets;
check(pos.count === ref.vertices, `vertices: ${pos.count} (file ${ref.vertices}), triangles ${geom.index.count / 3}`);
check(mesh.morphTargetInfluences?.length === k, `morphTargetInfluences: ${mesh.morphTargetInfluences?.length} (K = ${k})`);
check(morphs.length === k && geom.morphTargetsRelative, `morphAttributes.position: ${morphs.length}, relative ${geom.morphTargetsRelative}, normals ${geom.morphAttributes.normal?.length}`);
const dict = Object.entries(mesh.morphTargetDictionary ?? {}).sort((a, b) => a[1] - b[1]).map((e) => e[0]);
check(JSON.stringify(dict) === JSON.stringify(ref.names), `morphTargetDictionary: ${dict.join(' ')}`);
console.log(`      material ${mesh.material.type} "${mesh.material.name}", doubleSided ${mesh.material.side === THREE.DoubleSide}, colour #${mesh.material.color.getHexString()}, vertexColors ${mesh.material.vertexColors}`);
if (ref.colours) {
	const col = geom.attributes.color;
	const n = ref.colours.length / ref.vertices;
	let dc = Infinity;
	if (col && col.itemSize === n && col.count === ref.vertices) {
		dc = 0;
		for (let i = 0; i < col.count * n; i++) dc = Math.max(dc, Math.abs(col.array[i] - ref.colours[i]));
	}
	check(dc < 1e-7 && mesh.material.vertexColors, `attributes.color (${col?.array.constructor.name}, itemSize ${col?.itemSize}, normalized ${col?.normalized}) vs COLOR_0: max abs difference ${dc.toExponential(2)}`);
}

check(gltf.animations.length === 1 && gltf.animations[0].name === 'speech', `clips: ${gltf.animations.map((c) => c.name)}`);
const clip = gltf.animations[0];
check(Math.abs(clip.duration - ref.duration) < 1e-6, `clip duration ${clip.duration.toFixed(6)} s (last key ${ref.duration.toFixed(6)} s), tracks ${clip.tracks.map((t) => `${t.name} (${t.times.length} keys, ${t.getInterpolation() === THREE.InterpolateLinear ? 'linear' : t.getInterpolation()})`)}`);

const mixer = new THREE.AnimationMixer(gltf.scene);
const action = mixer.clipAction(clip);
action.setLoop(THREE.LoopOnce);
action.clampWhenFinished = true;
action.play();
let now = 0, worstW = 0, worstP = 0;
mixer.update(0);
for (const s of ref.samples) {
	mixer.update(s.t - now);
	now = s.t;
	const w = mesh.morphTargetInfluences;
	const dw = Math.max(...s.weights.map((x, j) => Math.abs(x - w[j])));
	let dp = 0, moved = 0;
	for (let i = 0; i < pos.count * 3; i++) {
		let p = pos.array[i];
		for (let j = 0; j < k; j++) p += w[j] * morphs[j].array[i];
		dp = Math.max(dp, Math.abs(p - s.positions[i]));
		moved = Math.max(moved, Math.abs(p - pos.array[i]));
	}
	worstW = Math.max(worstW, dw);
	worstP = Math.max(worstP, dp);
	console.log(`      t=${s.t.toFixed(4)} s (action time ${action.time.toFixed(4)}): max |dw| ${dw.toExponential(2)}, max |dp| ${dp.toExponential(2)} m (moved up to ${(moved * 1e3).toFixed(2)} mm)`);
}
check(worstW < 1e-6, `weights vs pygltflib: max abs difference ${worstW.toExponential(2)}`);
check(worstP < 1e-6, `morphed positions vs pygltflib: max abs difference ${worstP.toExponential(2)} m`);
// the Khronos validator too, where it is installed beside three (npm install gltf-validator)
try {
	const validator = (await import(pathToFileURL(path.join(process.cwd(), 'node_modules/gltf-validator/index.js')))).default;
	const report = await validator.validateBytes(new Uint8Array(buf), { maxIssues: 20 });
	const i = report.issues;
	check(i.numErrors === 0 && i.numWarnings === 0, `gltf-validator ${validator.version()}: ${i.numErrors} errors, ${i.numWarnings} warnings, ${i.numInfos} infos, ${i.numHints} hints`);
	for (const m of i.messages) console.log(`  ${m.code} ${m.pointer ?? ''}: ${m.message}`);
} catch (e) {
	if (e.code !== 'ERR_MODULE_NOT_FOUND') throw e;
	console.log('      (gltf-validator not installed: skipped)');
}
console.log(failed.length ? 'FAILED: ' + failed.join('; ') : 'all checks passed');
process.exit(failed.length ? 1 : 0);
