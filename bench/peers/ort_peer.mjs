// The ONNX Runtime peer of scripts/bench-peers: runs the action step exported by onnx_export.py with
// onnxruntime-node (its bundled CPU build; `npm ci --ignore-scripts` in this folder installs it).
//
//   node bench/peers/ort_peer.mjs DIR [--threads N] [--warmup W] [--steps S] [--json OUT.json]
//
// DIR holds step.onnx (and its external data files) and step-check.safetensors. Before timing, every case in the
// check file must come out as PyTorch's float32 step computed it (velocity and hidden, |a - b| <= 1e-3 + 1e-3 |b|);
// otherwise it exits 1. Then it times S step evaluations after W warm-up ones, alternating the cases, and reports
// p50 / p90 / max in milliseconds. Threads: each intraOpNumThreads from 1 to N (default 2) is timed in its own
// session (one inter-op thread, sequential execution, all graph optimizations) and the fastest p50 is reported, with
// the others in the JSON: on a shared host 1 thread can beat 2.
import { readFileSync, writeFileSync } from 'node:fs';
import { join } from 'node:path';
import { performance } from 'node:perf_hooks';
import ort from 'onnxruntime-node';

function fail(msg) {
  console.error(`ort_peer: ${msg}`);
  process.exit(1);
}

function parseArgs(argv) {
  const a = { dir: null, threads: 2, warmup: 3, steps: 20, json: null };
  for (let i = 0; i < argv.length; ++i) {
    const v = argv[i];
    if (v === '--threads') a.threads = Number(argv[++i]);
    else if (v === '--warmup') a.warmup = Number(argv[++i]);
    else if (v === '--steps') a.steps = Number(argv[++i]);
    else if (v === '--json') a.json = argv[++i];
    else if (!v.startsWith('--') && a.dir === null) a.dir = v;
    else fail(`unknown argument '${v}'`);
  }
  if (a.dir === null) fail('usage: ort_peer.mjs DIR [--threads N] [--warmup W] [--steps S] [--json OUT.json]');
  if (!(a.threads >= 1 && a.steps >= 1 && a.warmup >= 0)) fail('--threads and --steps must be >= 1, --warmup >= 0');
  return a;
}

// safetensors: u64 header length, JSON header, data; F32 and U8/BOOL are all this file holds.
function readSafetensors(path) {
  const buf = readFileSync(path);
  const n = Number(buf.readBigUInt64LE(0));
  const header = JSON.parse(buf.subarray(8, 8 + n).toString('utf8'));
  const out = {};
  for (const [name, info] of Object.entries(header)) {
    if (name === '__metadata__') continue;
    const [b, e] = info.data_offsets;
    const bytes = buf.subarray(8 + n + b, 8 + n + e);
    let data;
    if (info.dtype === 'F32') data = new Float32Array(new Uint8Array(bytes).buffer);  // copied: aligned
    else if (info.dtype === 'U8' || info.dtype === 'BOOL') data = new Uint8Array(bytes);
    else fail(`${path}: tensor ${name}: unexpected dtype ${info.dtype}`);
    out[name] = { dtype: info.dtype, shape: info.shape, data };
  }
  return out;
}

function percentiles(v) {
  const s = [...v].sort((x, y) => x - y);
  const rank = (p) => s[Math.min(s.length - 1, Math.max(0, Math.ceil(p * s.length) - 1))];  // as wam bench
  return { p50: rank(0.5), p90: rank(0.9), max: s[s.length - 1] };
}

function maxDiff(name, got, want) {
  let worst = 0, bad = 0;
  for (let i = 0; i < want.length; ++i) {
    const d = Math.abs(got[i] - want[i]);
    worst = Math.max(worst, d);
    if (!(d <= 1e-3 + 1e-3 * Math.abs(want[i]))) ++bad;
  }
  console.error(`ort_peer: check ${name}: max |ort - torch| = ${worst.toPrecision(3)}`);
  if (bad) fail(`check ${name} FAILED: ${bad} of ${want.length} values beyond 1e-3 + 1e-3|torch|; not timing it`);
  return worst;
}

const args = parseArgs(process.argv.slice(2));
const check = readSafetensors(join(args.dir, 'step-check.safetensors'));

async function timeWith(threads) {
  const loadStart = performance.now();
  const session = await ort.InferenceSession.create(join(args.dir, 'step.onnx'), {
    intraOpNumThreads: threads, interOpNumThreads: 1, executionMode: 'sequential', graphOptimizationLevel: 'all',
  });
  const loadS = (performance.now() - loadStart) / 1e3;
  const context = {};
  for (const name of session.inputNames) {
    if (['x', 't', 'r'].includes(name)) continue;
    const t = check[name];
    if (!t) fail(`step-check.safetensors has no tensor for the model input ${name}`);
    context[name] = name === 'context_mask' ? new ort.Tensor('bool', t.data, t.shape)
                                            : new ort.Tensor('float32', t.data, t.shape);
  }
  const cases = [];
  for (let i = 0; check[`case.${i}.x`]; ++i) {
    const c = (k) => check[`case.${i}.${k}`];
    cases.push({
      feeds: { ...context, x: new ort.Tensor('float32', c('x').data, c('x').shape),
               t: new ort.Tensor('float32', c('t').data, []), r: new ort.Tensor('float32', c('r').data, []) },
      velocity: c('velocity').data, hidden: c('hidden').data,
      label: `case ${i} (t ${c('t').data[0].toFixed(4)}, r ${c('r').data[0].toFixed(4)})`,
    });
  }
  if (!cases.length) fail('step-check.safetensors holds no case.0.x');
  const checks = {};
  for (const c of cases) {
    const out = await session.run(c.feeds);
    checks[`${c.label} velocity`] = maxDiff(`${c.label} velocity`, out.velocity.data, c.velocity);
    checks[`${c.label} hidden`] = maxDiff(`${c.label} hidden`, out.hidden.data, c.hidden);
  }
  const stepMs = [];
  for (let i = 0; i < args.warmup + args.steps; ++i) {
    const start = performance.now();
    await session.run(cases[i % cases.length].feeds);
    if (i >= args.warmup) stepMs.push(performance.now() - start);
  }
  await session.release();
  const r = { intra_op_threads: threads, load_s: loadS, checks, steps: stepMs.length, step_ms: percentiles(stepMs) };
  console.error(`ort_peer: fp32, intraOpNumThreads ${threads}: step p50 ${r.step_ms.p50.toFixed(2)} ms ` +
                `(${stepMs.length} steps; session created in ${loadS.toFixed(1)} s)`);
  return r;
}

const tried = [];
for (let n = 1; n <= args.threads; ++n) tried.push(await timeWith(n));
const best = tried.reduce((a, b) => (b.step_ms.p50 < a.step_ms.p50 ? b : a));
const result = { impl: 'ort-fp32', onnxruntime: ort.env.versions.node ?? ort.env.versions.common, ...best,
                 tried: tried.map((r) => ({ intra_op_threads: r.intra_op_threads, step_ms: r.step_ms })) };
if (args.json) writeFileSync(args.json, JSON.stringify(result, null, 2) + '\n');
